"""`hil sweep`: Monte-Carlo campaigns over noise seeds and car parameters, run as Ray tasks.

One module per job: `spec` (ranges, the seeded design, run keys), `worker`
(one run flown and scored in-process; what a Ray task calls), `capture`
(which drift the car ended in), `runner` (Ray: local or a cluster, tasks,
retries), `table` (runs.csv, atomic appends, resume), `summary`
(summary.json, sweep.png), `cli` (the command).
"""
