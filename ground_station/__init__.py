"""ground_station: the laptop side of drift-hil (imports protocol only).

Modules:
    cli         `ground-station` (record, cmd, report)
    recorder    Zenoh subscriptions -> bounded queue -> writer thread (LogSink: validate, MCAP,
                Foxglove channels, Rerun), liveliness watch, 10 Hz heartbeat
    rerun_view  batched Rerun logging (send_columns) and the blueprint
    commands    one command as a Zenoh get, with exit codes
    seqtrack    lost-message accounting from seq gaps
    zconf       Zenoh config from file + flags (scouting and gossip always off)
    report      the paper's table and plot for a logged HIL run (`ground-station report`, `hil report`)
    metrics     the paper's error metrics over hold windows (pure: RunSeries in, dict out)
    series      an MCAP log read back as a RunSeries (truth joined with the agent's state)
"""
