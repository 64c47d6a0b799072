"""The VM tier's entry point on the host: boot once, run ``pytest -m vcan`` inside, demand a clean pass.

Not marked ``vcan`` on purpose: this is the test CI runs on a kernel without
CAN. It fails, naming what is missing, if qemu, the kernel package or
virtme-ng cannot be had; set DRIFT_HIL_SKIP_VM=1 to skip it knowingly.
Knobs: DRIFT_HIL_VM_BUDGET_S (guest budget, default 480 s), DRIFT_HIL_VM_TESTS
(space-separated paths, default tests/vm/vcan), and those in vmctl.py.
"""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.slow

GUEST_TAIL_LINES = 200


def _tail(text: str, lines: int = GUEST_TAIL_LINES) -> str:
    return "\n".join(text.splitlines()[-lines:])


def test_vcan_tier_passes_in_vm(vcan_tier) -> None:
    if vcan_tier.error is not None:
        pytest.fail(vcan_tier.error + (f"\n{vcan_tier.host}" if vcan_tier.host else ""), pytrace=False)
    res, junit = vcan_tier.result, vcan_tier.junit
    where = f"(guest files in {res.rwdir}; command: {' '.join(vcan_tier.command)})"
    print(f"VM tier: setup {vcan_tier.setup_s:.1f} s, boot {res.boot_s:.1f} s, total {res.total_s:.1f} s, "
          f"guest rc {res.returncode} {where}\n{vcan_tier.host}")
    if junit is not None:
        for case, outcome in junit.cases:
            print(f"  guest {outcome:8s} {case}")

    if res.returncode == 124:
        pytest.fail(
            f"guest pytest exceeded its budget of {vcan_tier.budget_s:.0f} s (DRIFT_HIL_VM_BUDGET_S) {where}\n"
            f"--- guest output (tail) ---\n{_tail(res.output)}",
            pytrace=False,
        )
    if res.returncode != 0:
        pytest.fail(
            f"guest pytest exited {res.returncode} {where}\n--- guest output (tail) ---\n{_tail(res.output)}",
            pytrace=False,
        )
    assert junit is not None, f"guest wrote no junit report {where}\n{_tail(res.output)}"
    assert junit.tests > 0, f"no vcan test ran in the guest {where}\n{_tail(res.output)}"
    # Inside the VM vcan0 exists, so a skip there means a test did not test.
    assert junit.skipped == 0, (
        f"{junit.skipped} vcan test(s) skipped inside the VM: "
        f"{[c for c, o in junit.cases if o == 'skipped']} {where}\n{_tail(res.output)}"
    )
    assert junit.failures == 0 and junit.errors == 0
