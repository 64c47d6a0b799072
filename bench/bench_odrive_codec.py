"""The ODrive codec's and the IMU node's hot calls, today against another revision, side by side in one process.

The cyclic traffic of a lockstep run is ~3,200 frames per simulated second: the emulators build
encoder-estimate, torque and heartbeat frames, the driver sends input-torque frames, and both sides
decode what they receive; the IMU emulator packs and clamps two vectors per sample (400 a simulated
second) and the agent assembles each sample from its three frames (200). This times each of those calls (per-call median over repeats, interleaved
old/new so load on the shared machine hits both alike).

Usage: python bench/bench_odrive_codec.py [--baseline REV] [--n 20000] [--repeats 7]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._baseline import module_at  # noqa: E402
from protocol import imu_node as new_imu  # noqa: E402
from protocol import odrive as new  # noqa: E402


def cases(od):
    enc = od.encoder_estimates_frame(1, 12.5, 7.25)
    tq = od.torques_frame(2, 0.31, 0.29)
    it = od.input_torque_frame(3, 0.42)
    hb = od.heartbeat_frame(0, 0, 8, 0, True)
    return {
        "encoder_estimates_frame": lambda: od.encoder_estimates_frame(1, 12.5, 7.25),
        "torques_frame": lambda: od.torques_frame(2, 0.31, 0.29),
        "input_torque_frame": lambda: od.input_torque_frame(3, 0.42),
        "heartbeat_frame": lambda: od.heartbeat_frame(0, 0, 8, 0, True),
        "decode encoder estimates": lambda: od.decode_odrive(enc[0], enc[1]),
        "decode torques": lambda: od.decode_odrive(tq[0], tq[1]),
        "decode input torque": lambda: od.decode_odrive(it[0], it[1]),
        "decode heartbeat": lambda: od.decode_odrive(hb[0], hb[1]),
    }


def _assemble_one_sample(imu):
    """The agent's receive side: one sample's three frames into a running assembler (200 a simulated second)."""
    frames = [imu.sample_payloads(c, (0.1, -0.2, 1.3), (0.5, 0.1, 9.81)) for c in range(256)]
    asm, k = imu.ImuAssembler(), [0]

    def one() -> None:
        k[0] = i = (k[0] + 1) & 0xFF
        for aid, data in frames[i]:
            asm.push_frame(aid, data)
    return one


def imu_cases(imu):
    return {
        "imu: pack a vector": lambda: imu._pack_vec("gyro", 3, (0.1, -0.2, 1.3), imu.GYRO_LSB),
        "imu: clamp_axes": lambda: imu.clamp_axes((0.1, -0.2, 1.3), imu.GYRO_LSB),
        "imu: assemble a sample (3 frames)": _assemble_one_sample(imu),
    }


def per_call_us(f, n):
    t0 = time.perf_counter()
    for _ in range(n):
        f()
    return (time.perf_counter() - t0) / n * 1e6


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--baseline", default="30ef465")
    ap.add_argument("--n", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=7)
    a = ap.parse_args()
    old = module_at(a.baseline, "protocol/odrive.py")
    co, cn = cases(old), cases(new)
    co.update(imu_cases(module_at(a.baseline, "protocol/imu_node.py")))
    cn.update(imu_cases(new_imu))
    import dataclasses

    def same(x, y):
        if dataclasses.is_dataclass(x):
            return type(x).__name__ == type(y).__name__ and dataclasses.astuple(x) == dataclasses.astuple(y)
        return x == y

    for k in cn:  # same bytes / same message
        assert same(co[k](), cn[k]()), k
    print(f"{'call':<34} {a.baseline + ' us':>10} {'now us':>10} {'now/old':>8}")
    for k in cn:
        o, nw = [], []
        for _ in range(a.repeats):
            o.append(per_call_us(co[k], a.n))
            nw.append(per_call_us(cn[k], a.n))
        mo, mn = statistics.median(o), statistics.median(nw)
        print(f"{k:<34} {mo:>10.2f} {mn:>10.2f} {mn / mo:>8.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
