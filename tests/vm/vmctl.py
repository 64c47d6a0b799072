#!/usr/bin/env python3
"""Boot a throw-away VM with a real SocketCAN ``vcan0`` and run one command in it.

Why this exists: the development/CI machines run a kernel without CAN (no vcan
module, ``socket(AF_CAN)`` fails with EAFNOSUPPORT), and python-can's
``socketcan`` interface must be tested against a real kernel, never a
monkeypatched one. So we borrow Debian's stock kernel (its package ships vcan,
can and can-raw as modules), boot it under qemu with virtme-ng, share the host's
root filesystem read-only (so the project's venv works unchanged in the guest),
load the CAN modules, create vcan0 and run the command as root.

virtme-ng cannot hand the guest's output or exit status back on a host without
udevd, so the guest writes them into a shared read/write directory (``rwdir``)
that the host reads after qemu exits.

Usage as a script::

    python tests/vm/vmctl.py ensure                 # host tools + kernel into the cache
    python tests/vm/vmctl.py run -- ip -d link show vcan0
    python tests/vm/vmctl.py run --timeout 600 -- python -m pytest -m vcan tests/vm/vcan

Environment knobs (all optional):

    DRIFT_HIL_VM_CACHE      cache folder (default ~/.cache/drift-hil/vm)
    DRIFT_HIL_VM_KERNEL     Debian kernel ABI to use, e.g. 6.1.0-58-amd64
                            (default: whatever linux-image-amd64 depends on)
    DRIFT_HIL_VM_KVM        1 = force KVM, 0 = force software emulation
                            (default: KVM only if /dev/kvm is usable and the CPU
                            shows vmx/svm; without them KVM hangs)
    DRIFT_HIL_VM_CPUS       guest CPUs (default 2)
    DRIFT_HIL_VM_MEMORY     guest memory (default 1G)
    DRIFT_HIL_VM_VNG_ARGS   extra vng arguments, e.g. "--verbose" (kernel log
                            then lands in <rwdir>/console.log)
    DRIFT_HIL_VM_FAST_FS    0 = do not re-mount the Python install, venv and
                            repo with 9p cache=loose in the guest (default 1)
    DRIFT_HIL_VM_TSC        0 = keep the guest kernel's own clocksource choice
                            under software emulation (default 1: tsc=reliable
                            clocksource=tsc; the HPET it picks is slow to read)
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import fcntl
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Sequence

DEFAULT_CACHE_DIR = Path("~/.cache/drift-hil/vm")
DEFAULT_BUDGET_S = 8 * 60.0
VIRTME_REQUIREMENT = "virtme-ng>=1.42"

# Host binary -> Debian package that provides it. virtme-ng needs busybox for
# its initramfs and file/strings to read the kernel's version; depmod builds
# the modules.dep that Debian's package does not ship.
HOST_TOOLS: dict[str, str] = {
    "qemu-system-x86_64": "qemu-system-x86",
    "busybox": "busybox-static",
    "depmod": "kmod",
    "modprobe": "kmod",
    "ip": "iproute2",
    "file": "file",
    "strings": "binutils",
    "timeout": "coreutils",
}

# The guest needs these modules; virtme-ng loads its own (virtio, 9p) itself.
# can_bcm backs python-can's send_periodic() on socketcan.
GUEST_MODULES = ("can", "can_raw", "can_bcm", "vcan")

# Guest exit codes that mean "the VM plumbing failed", not "your command failed".
RC_SETUP_FAILED = 200
RC_TIMEOUT = 124  # what coreutils `timeout` returns

_SBIN_DIRS = ("/usr/local/sbin", "/usr/sbin", "/sbin")
_SAFE_PATH = re.compile(r"^/[A-Za-z0-9_./+-]+$")
# Trees that the guest's own boot (virtme's overlays) depends on; never shadow them.
_SYSTEM_TREES = {Path(p) for p in ("/", "/usr", "/usr/local", "/lib", "/etc", "/var", "/opt", "/home", "/root", "/tmp", "/work")}


class VmError(RuntimeError):
    """The VM tier could not do its job; the message says what is missing or what broke."""


class VmSetupError(VmError):
    """A host tool, the kernel, or virtme-ng could not be obtained."""


class VmRunError(VmError):
    """The VM was started but returned no result (crash, hang, guest setup failure)."""


@dataclasses.dataclass(frozen=True)
class KernelInfo:
    """A Debian kernel unpacked into the cache, ready for virtme-ng."""

    version: str  # uname -r, e.g. "6.1.0-58-amd64"
    package: str  # e.g. "linux-image-6.1.0-58-amd64-unsigned"
    package_version: str  # Debian version of that package
    root: Path  # folder the .deb was unpacked into
    vmlinuz: Path
    modules_dir: Path  # root/lib/modules/<version>


@dataclasses.dataclass(frozen=True)
class VmResult:
    """What one boot returned. ``output`` is the guest command's stdout+stderr."""

    returncode: int
    output: str = dataclasses.field(repr=False)
    boot_s: float  # host launch -> guest script started
    total_s: float  # host launch -> qemu exited
    rwdir: Path = Path()
    console: str = dataclasses.field(default="", repr=False)  # vng/qemu console (kernel messages, virtme-ng errors)


# ----------------------------------------------------------------- helpers


def _log(msg: str) -> None:
    print(f"[vmctl] {msg}", file=sys.stderr, flush=True)


def _which(name: str) -> str | None:
    """``shutil.which`` that also looks in sbin, which a non-login PATH may lack."""
    path = os.environ.get("PATH", "") + os.pathsep + os.pathsep.join(_SBIN_DIRS)
    return shutil.which(name, path=path)


def _run(cmd: Sequence[str], *, cwd: Path | None = None, timeout: float = 600.0) -> subprocess.CompletedProcess:
    try:
        return subprocess.run(list(cmd), cwd=cwd, capture_output=True, text=True, timeout=timeout, check=False)
    except FileNotFoundError as exc:
        raise VmSetupError(f"{cmd[0]} not found (needed for: {' '.join(cmd)})") from exc
    except subprocess.TimeoutExpired as exc:
        raise VmSetupError(f"{' '.join(cmd)} did not finish within {timeout:.0f} s") from exc


def _cache_dir(cache_dir: Path | str | None) -> Path:
    if cache_dir is None:
        cache_dir = os.environ.get("DRIFT_HIL_VM_CACHE") or DEFAULT_CACHE_DIR
    return Path(cache_dir).expanduser().resolve()


def venv_bin() -> Path:
    """The project's venv bin folder: the running interpreter's if it is a venv, else repo/.venv."""
    if sys.prefix != sys.base_prefix:
        return Path(sys.prefix) / "bin"
    candidate = Path(__file__).resolve().parents[2] / ".venv" / "bin"
    if candidate.is_dir():
        return candidate
    raise VmSetupError(
        "no project virtual environment: run this with the venv's python "
        "(e.g. .venv/bin/python tests/vm/vmctl.py ...) or create .venv in the repo"
    )


def repo_root() -> Path:
    return Path(__file__).resolve().parents[2]


# ----------------------------------------------------------------- host tools


def _apt_install(packages: Sequence[str], needed_for: str) -> None:
    if _which("apt-get") is None:
        raise VmSetupError(
            f"missing {needed_for} and no apt-get to install them: need Debian packages "
            + " ".join(sorted(set(packages)))
        )
    if os.geteuid() != 0:
        raise VmSetupError(
            f"missing {needed_for}; install as root: apt-get install -y --no-install-recommends "
            + " ".join(sorted(set(packages)))
        )
    pkgs = sorted(set(packages))
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    # Another session may hold the dpkg lock for a while; wait instead of failing.
    cmd = ["apt-get", "install", "-y", "-q", "-o", "DPkg::Lock::Timeout=300", "--no-install-recommends", *pkgs]
    _log("apt-get install " + " ".join(pkgs))
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if proc.returncode != 0:
        _log("apt-get install failed; running apt-get update and retrying")
        upd = subprocess.run(["apt-get", "update", "-q"], capture_output=True, text=True, env=env, check=False)
        if upd.returncode != 0:
            raise VmSetupError(
                f"missing {needed_for}; apt-get update failed, so cannot install {' '.join(pkgs)}:\n{upd.stderr[-2000:]}"
            )
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
        if proc.returncode != 0:
            raise VmSetupError(f"missing {needed_for}; apt-get install {' '.join(pkgs)} failed:\n{proc.stderr[-2000:]}")


def ensure_host_tools() -> dict[str, str]:
    """Make sure every host binary the VM tier needs exists; install the missing Debian packages."""
    missing = {tool: pkg for tool, pkg in HOST_TOOLS.items() if _which(tool) is None}
    if missing:
        what = "host tools " + ", ".join(f"{t} (package {p})" for t, p in missing.items())
        _log(f"missing {what}")
        _apt_install(list(missing.values()), what)
    still = [f"{t} (package {p})" for t, p in HOST_TOOLS.items() if _which(t) is None]
    if still:
        raise VmSetupError("host tools still missing after apt-get install: " + ", ".join(still))
    return {tool: str(_which(tool)) for tool in HOST_TOOLS}


def ensure_virtme(bin_dir: Path | None = None) -> Path:
    """virtme-ng lives in the project venv; pip-install it there if absent. Returns the vng path."""
    bin_dir = bin_dir or venv_bin()
    vng = bin_dir / "vng"
    if (bin_dir / "virtme-run").exists() and vng.exists():
        return vng
    python = bin_dir / "python"
    _log(f"installing {VIRTME_REQUIREMENT} into {bin_dir.parent}")
    proc = _run([str(python), "-m", "pip", "install", "-q", VIRTME_REQUIREMENT])
    if proc.returncode != 0 or not vng.exists():
        raise VmSetupError(f"could not pip install {VIRTME_REQUIREMENT} into {bin_dir.parent}:\n{proc.stderr[-2000:]}")
    return vng


def _check_qemu() -> None:
    qemu = _which("qemu-system-x86_64")
    if qemu is None:
        raise VmSetupError("qemu-system-x86_64 not found (Debian package qemu-system-x86)")
    proc = _run([qemu, "-version"], timeout=60)
    if proc.returncode != 0:
        raise VmSetupError(f"qemu-system-x86_64 cannot start: {(proc.stderr or proc.stdout).strip()[-2000:]}")


def kvm_usable() -> bool:
    """KVM only helps if the CPU exposes vmx/svm; with /dev/kvm but no extension qemu hangs."""
    forced = os.environ.get("DRIFT_HIL_VM_KVM")
    if forced in ("0", "1"):
        return forced == "1"
    if not os.access("/dev/kvm", os.R_OK | os.W_OK):
        return False
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return " vmx" in flags or " svm" in flags


# ----------------------------------------------------------------- kernel


def _resolve_kernel_abi() -> str:
    """The ABI that Debian's linux-image-amd64 meta package currently points at."""
    forced = os.environ.get("DRIFT_HIL_VM_KERNEL")
    if forced:
        return forced
    for attempt in (1, 2):
        proc = _run(["apt-cache", "depends", "linux-image-amd64"], timeout=120)
        for line in proc.stdout.splitlines():
            line = line.strip()
            if line.startswith("Depends:") and "linux-image-" in line:
                name = line.split(":", 1)[1].strip()
                return name.removeprefix("linux-image-")
        if attempt == 1:
            _log("apt-cache knows no linux-image-amd64; running apt-get update")
            upd = _run(["apt-get", "update", "-q"])
            if upd.returncode != 0:
                raise VmSetupError(f"apt-get update failed (needed to find the kernel package):\n{upd.stderr[-2000:]}")
    raise VmSetupError("cannot find the Debian kernel package: apt-cache depends linux-image-amd64 names none")


def _load_cached_kernel(cache: Path, abi: str | None) -> KernelInfo | None:
    marker = cache / "kernel.json"
    if not marker.exists():
        return None
    try:
        data = json.loads(marker.read_text())
        info = KernelInfo(
            version=data["version"],
            package=data["package"],
            package_version=data["package_version"],
            root=Path(data["root"]),
            vmlinuz=Path(data["vmlinuz"]),
            modules_dir=Path(data["modules_dir"]),
        )
    except (ValueError, KeyError, OSError):
        return None
    if abi is not None and info.version != abi:
        return None
    if not (info.vmlinuz.exists() and (info.modules_dir / "modules.dep").exists()):
        return None
    return info


@contextlib.contextmanager
def _cache_lock(cache: Path):
    """Serialise kernel setup between concurrent sessions sharing one cache."""
    with open(cache / ".lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def ensure_kernel(cache_dir: Path | str | None = None) -> KernelInfo:
    """Host tools plus Debian's kernel, unpacked and depmod'ed in ``cache_dir``. Idempotent.

    A warm cache answers without touching apt, so a run does not depend on the
    mirror once the kernel is there (set DRIFT_HIL_VM_KERNEL to pin another ABI).
    """
    cache = _cache_dir(cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    with _cache_lock(cache):
        ensure_host_tools()
        _check_qemu()
        return _ensure_kernel_locked(cache)


def _ensure_kernel_locked(cache: Path) -> KernelInfo:
    cached = _load_cached_kernel(cache, os.environ.get("DRIFT_HIL_VM_KERNEL"))
    if cached is not None:
        _log(f"kernel {cached.version} cached in {cached.root}")
        return cached

    for stale in cache.glob(".*.*"):  # staging folders of an interrupted unpack
        if stale.is_dir():
            shutil.rmtree(stale, ignore_errors=True)
    abi = _resolve_kernel_abi()
    package = f"linux-image-{abi}-unsigned"
    _log(f"downloading Debian package {package}")
    dl_dir = cache / "downloads"
    dl_dir.mkdir(exist_ok=True)
    for old in dl_dir.glob(f"{package}_*.deb"):
        old.unlink()
    proc = _run(["apt-get", "download", "-q", package], cwd=dl_dir)
    if proc.returncode != 0:
        _log("apt-get download failed; running apt-get update and retrying")
        _run(["apt-get", "update", "-q"])
        proc = _run(["apt-get", "download", "-q", package], cwd=dl_dir)
    debs = sorted(dl_dir.glob(f"{package}_*.deb"))
    if proc.returncode != 0 or not debs:
        raise VmSetupError(f"apt-get download {package} failed (kernel image for the VM tier):\n{proc.stderr[-2000:]}")
    deb = debs[-1]
    pkg_version = _run(["dpkg-deb", "-f", str(deb), "Version"]).stdout.strip()

    root = cache / abi
    staging = Path(tempfile.mkdtemp(prefix=f".{abi}.", dir=cache))
    _log(f"unpacking {deb.name} ({deb.stat().st_size / 1e6:.0f} MB)")
    proc = _run(["dpkg-deb", "-x", str(deb), str(staging)])
    if proc.returncode != 0:
        shutil.rmtree(staging, ignore_errors=True)
        raise VmSetupError(f"dpkg-deb -x {deb} failed:\n{proc.stderr[-2000:]}")
    # bookworm ships /lib/modules and /boot; be tolerant of a /usr-merged layout.
    mods_parent = staging / "lib" / "modules"
    if not mods_parent.is_dir():
        mods_parent = staging / "usr" / "lib" / "modules"
    versions = [p.name for p in mods_parent.iterdir()] if mods_parent.is_dir() else []
    if len(versions) != 1:
        shutil.rmtree(staging, ignore_errors=True)
        raise VmSetupError(f"{deb.name}: expected one lib/modules/<version>, found {versions}")
    version = versions[0]
    depmod_base = mods_parent.parent.parent  # depmod -b wants <base>/lib/modules/<version>
    _log(f"depmod -a -b {depmod_base} {version}")
    proc = _run([str(_which("depmod")), "-a", "-b", str(depmod_base), version])
    if proc.returncode != 0:
        shutil.rmtree(staging, ignore_errors=True)
        raise VmSetupError(f"depmod failed for {version}:\n{proc.stderr[-2000:]}")

    if root.exists():
        shutil.rmtree(root)
    staging.rename(root)
    rel_mods = mods_parent.relative_to(staging) / version
    vmlinuz_candidates = sorted((root / "boot").glob("vmlinuz-*"))
    if not vmlinuz_candidates:
        raise VmSetupError(f"{deb.name}: no boot/vmlinuz-* inside the package")
    info = KernelInfo(
        version=version,
        package=package,
        package_version=pkg_version,
        root=root,
        vmlinuz=vmlinuz_candidates[0],
        modules_dir=root / rel_mods,
    )
    # modprobe treats '-' and '_' alike (the file is can-raw.ko); so do we.
    deps = (info.modules_dir / "modules.dep").read_text().replace("-", "_")
    for mod in GUEST_MODULES:
        if f"/{mod}.ko" not in deps:
            raise VmSetupError(f"kernel {version} has no {mod} module (looked in {info.modules_dir}/modules.dep)")
    marker = {k: str(v) for k, v in dataclasses.asdict(info).items()}
    (cache / "kernel.json").write_text(json.dumps(marker, indent=2) + "\n")
    deb.unlink()  # 60+ MB we no longer need; the unpacked tree is the cache
    _log(f"kernel {version} ready in {root}")
    return info


# ----------------------------------------------------------------- running


_GUEST_SCRIPT = """\
#!/bin/sh
# Written by vmctl.py; runs inside the guest as root.
RW={rw}
echo "$(cut -d' ' -f1 /proc/uptime)" > "$RW/started"
exec > "$RW/output.log" 2>&1
fail() {{ echo "vmctl guest setup failed: $*"; echo {rc_setup} > "$RW/rc.tmp"; mv "$RW/rc.tmp" "$RW/rc"; sync; exit {rc_setup}; }}
for m in {modules}; do
    modprobe -d {modroot} "$m" || fail "modprobe -d {modroot} $m"
done
ip link add dev vcan0 type vcan || fail "ip link add vcan0"
ip link set vcan0 txqueuelen 1000 || fail "ip link set vcan0 txqueuelen 1000"
ip link set up vcan0 || fail "ip link set up vcan0"
export PATH={venv_bin}:/usr/local/sbin:/usr/sbin:/sbin:$PATH
export VIRTUAL_ENV={venv}
export DRIFT_HIL_IN_VM=1
export DRIFT_HIL_VM_RWDIR="$RW"
export PYTHONDONTWRITEBYTECODE=1
export HOME=/tmp
export HYPOTHESIS_STORAGE_DIRECTORY=/tmp/hypothesis
# No numba in the guest: under software emulation `import numba` alone takes ~27 s and every process
# (agent, virtual car) pays it, and the host's compiled cache does not fit qemu's CPU. DRIFT_NO_JIT=1 runs
# the plant interpreted (bit for bit the same) and the agent's UKF on its filterpy backend (equal to 1e-11).
export DRIFT_NO_JIT=1
{fast_fs}
cd {cwd} || fail "cd {cwd}"
timeout -k 10 {budget} sh {rw}/command.sh
rc=$?
[ $rc -eq {rc_timeout} ] && echo "vmctl: guest command exceeded its budget of {budget} s"
echo $rc > "$RW/rc.tmp"
mv "$RW/rc.tmp" "$RW/rc"
sync
"""


def fast_fs_dirs(rw: Path, workdir: Path, bin_dir: Path) -> list[Path]:
    """Trees to re-mount in the guest with 9p ``cache=loose``.

    virtme-ng shares the host root over 9p without caching, so every stat and
    open is a round trip through emulated virtio; Python's imports do thousands
    of them. A second, read-only, cached 9p mount of the Python install, the
    venv and the repo made ``python -c pass`` ~4x and ``import can`` ~2.5x
    faster in the guest. Safe because the guest only reads these trees while
    the host leaves them alone during a run.
    """
    if os.environ.get("DRIFT_HIL_VM_FAST_FS", "1") == "0":
        return []
    candidates = [Path(sys.base_prefix).resolve(), bin_dir.parent.resolve(), workdir.resolve(), repo_root()]
    picked: list[Path] = []
    for d in candidates:
        if d in _SYSTEM_TREES or not d.is_dir() or not _SAFE_PATH.match(str(d)):
            continue
        if rw == d or d in rw.parents:  # would hide the rwdir mount
            continue
        if any(d == p or p in d.parents for p in picked):
            continue
        picked = [p for p in picked if d not in p.parents]
        picked.append(d)
    return picked


def new_run_dir(prefix: str = "run-", cache_dir: Path | str | None = None, keep: int = 10) -> Path:
    """A fresh rwdir under <cache>/runs; older run folders beyond ``keep`` are removed."""
    runs = _cache_dir(cache_dir) / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    old = sorted((p for p in runs.iterdir() if p.is_dir()), key=lambda p: p.stat().st_mtime)
    for stale in old[: max(0, len(old) - keep + 1)]:
        shutil.rmtree(stale, ignore_errors=True)
    return Path(tempfile.mkdtemp(prefix=prefix + time.strftime("%Y%m%d-%H%M%S-"), dir=runs))


def _command_text(command: str | Sequence[str]) -> str:
    if isinstance(command, str):
        return command
    return shlex.join(list(command))


def _kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait(timeout=30)


def run_in_vm(
    command: str | Sequence[str],
    timeout_s: float = DEFAULT_BUDGET_S,
    rwdir: Path | str | None = None,
    *,
    kernel: KernelInfo | None = None,
    cwd: Path | str | None = None,
    cpus: int | None = None,
    memory: str | None = None,
    cache_dir: Path | str | None = None,
) -> VmResult:
    """Boot once, bring up vcan0, run ``command`` as root in ``cwd`` (default: repo root).

    ``timeout_s`` is the guest command's budget; the host allows boot and
    shutdown on top and kills qemu if even that runs out. ``rwdir`` (created
    if missing; a fresh folder under the cache if None) receives the guest's
    files: output.log, rc, started, command.sh, guest.sh, console.log. It must
    not be under /tmp: the guest overlays /tmp, so its writes there never reach the host.
    """
    kernel = kernel or ensure_kernel(cache_dir)
    bin_dir = venv_bin()
    vng = ensure_virtme(bin_dir)
    if rwdir is None:
        rw = new_run_dir("run-", cache_dir)
    else:
        rw = Path(rwdir).expanduser().resolve()
        rw.mkdir(parents=True, exist_ok=True)
    if rw == Path("/tmp") or Path("/tmp") in rw.parents:
        raise VmError(f"rwdir {rw} is under /tmp; the guest overlays /tmp, so its writes there never reach the host")
    for stale in ("rc", "rc.tmp", "started", "output.log"):
        (rw / stale).unlink(missing_ok=True)
    workdir = Path(cwd).resolve() if cwd else repo_root()
    budget = max(1, int(round(timeout_s)))

    fast = fast_fs_dirs(rw, workdir, bin_dir)
    fast_lines = [
        f"mount -t 9p -o ro,trans=virtio,version=9p2000.L,cache=loose,msize=524288 dh{i} {shlex.quote(str(d))}"
        f" || echo 'vmctl: cached mount of {d} failed; using the uncached root'"
        for i, d in enumerate(fast)
    ]
    (rw / "command.sh").write_text(_command_text(command) + "\n")
    (rw / "guest.sh").write_text(
        _GUEST_SCRIPT.format(
            rw=shlex.quote(str(rw)),
            rc_setup=RC_SETUP_FAILED,
            rc_timeout=RC_TIMEOUT,
            modules=" ".join(GUEST_MODULES),
            modroot=shlex.quote(str(kernel.modules_dir.parent.parent.parent)),
            venv_bin=shlex.quote(str(bin_dir)),
            venv=shlex.quote(str(bin_dir.parent)),
            cwd=shlex.quote(str(workdir)),
            budget=budget,
            fast_fs="\n".join(fast_lines),
        )
    )

    cmd = [
        str(vng),
        "--run", str(kernel.vmlinuz),
        "--force-9p",
        "--user", "root",
        "--cpus", str(cpus or int(os.environ.get("DRIFT_HIL_VM_CPUS", "2"))),
        "--memory", memory or os.environ.get("DRIFT_HIL_VM_MEMORY", "1G"),
        "--rwdir", str(rw),
        "--cwd", str(workdir),
        "--exec", f"sh {shlex.quote(str(rw / 'guest.sh'))}",
    ]
    if fast:
        virtfs = " ".join(
            f"-virtfs local,path={d},mount_tag=dh{i},security_model=none,readonly=on" for i, d in enumerate(fast)
        )
        cmd[-2:-2] = [f"--qemu-opts={virtfs}"]  # vng wants --qemu-opts last before --exec
    if not kvm_usable():
        cmd.insert(1, "--disable-kvm")
        if os.environ.get("DRIFT_HIL_VM_TSC", "1") != "0":
            # Under TCG the kernel marks the TSC unstable ("TSCs unsynchronized") and falls back to the
            # HPET, an emulated MMIO read on every clock read: time.monotonic() cost ~20-40 us and the
            # vehicle-agent/hil plant/ground-station processes used ~25% more CPU. The guest is thrown
            # away after one command, so trust the (host-derived) TSC.
            cmd[1:1] = ["--append", "tsc=reliable", "--append", "clocksource=tsc"]
    extra = shlex.split(os.environ.get("DRIFT_HIL_VM_VNG_ARGS", ""))
    if extra:
        cmd[1:1] = extra
    env = dict(os.environ)
    # vng runs virtme-run from PATH; sbin holds depmod/modprobe on Debian.
    env["PATH"] = os.pathsep.join([str(bin_dir), env.get("PATH", ""), *_SBIN_DIRS])
    host_limit = budget + 180.0  # boot (~10 s emulated), shutdown, and slack

    _log(f"booting {kernel.version} ({'KVM' if '--disable-kvm' not in cmd else 'software emulation'}), rwdir {rw}")
    t0 = time.monotonic()
    boot_s = float("nan")
    with open(rw / "console.log", "w") as console:
        proc = subprocess.Popen(
            cmd, stdin=subprocess.DEVNULL, stdout=console, stderr=subprocess.STDOUT,
            env=env, cwd=workdir, start_new_session=True,
        )
        try:
            while True:
                try:
                    proc.wait(timeout=0.2)
                    break
                except subprocess.TimeoutExpired:
                    pass
                now = time.monotonic() - t0
                if boot_s != boot_s and (rw / "started").exists():
                    boot_s = now
                    _log(f"guest up after {boot_s:.1f} s")
                if now > host_limit:
                    _kill_group(proc)
                    raise VmRunError(
                        f"VM did not exit within {host_limit:.0f} s (guest budget {budget} s); killed it. "
                        f"Console tail:\n{_tail(rw / 'console.log')}\nGuest output tail:\n{_tail(rw / 'output.log')}"
                    )
        except BaseException:
            if proc.poll() is None:
                _kill_group(proc)
            raise
    total_s = time.monotonic() - t0
    if boot_s != boot_s and (rw / "started").exists():
        boot_s = total_s
    console_text = (rw / "console.log").read_text(errors="replace")
    output = (rw / "output.log").read_text(errors="replace") if (rw / "output.log").exists() else ""
    rc_file = rw / "rc"
    if not rc_file.exists():
        what = "the guest never started its script" if not (rw / "started").exists() else "the guest script did not finish"
        raise VmRunError(
            f"VM exited (vng rc {proc.returncode}) after {total_s:.1f} s but {what}. "
            f"Console tail:\n{_tail_text(console_text)}\nGuest output tail:\n{_tail_text(output)}"
        )
    returncode = int(rc_file.read_text().strip() or "-1")
    if returncode == RC_SETUP_FAILED:
        raise VmRunError(f"guest setup failed:\n{_tail_text(output)}\nConsole tail:\n{_tail_text(console_text)}")
    _log(f"guest rc {returncode}; boot {boot_s:.1f} s, total {total_s:.1f} s")
    return VmResult(returncode, output, boot_s, total_s, rw, console_text)


def _tail_text(text: str, lines: int = 40) -> str:
    return "\n".join(text.splitlines()[-lines:])


def _tail(path: Path, lines: int = 40) -> str:
    try:
        return _tail_text(path.read_text(errors="replace"), lines)
    except OSError:
        return "(none)"


# ----------------------------------------------------------------- CLI


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="vmctl", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    p_ensure = sub.add_parser("ensure", help="install host tools, download and unpack the kernel")
    p_ensure.add_argument("--cache-dir", default=None)
    p_run = sub.add_parser("run", help="boot once and run a command with vcan0 up (after --)")
    p_run.add_argument("--cache-dir", default=None)
    p_run.add_argument("--timeout", type=float, default=DEFAULT_BUDGET_S, help="guest command budget, s")
    p_run.add_argument("--rwdir", default=None, help="shared folder for the guest's output (not under /tmp)")
    p_run.add_argument("command", nargs=argparse.REMAINDER)
    args = parser.parse_args(argv)

    try:
        if args.cmd == "ensure":
            t0 = time.monotonic()
            info = ensure_kernel(args.cache_dir)
            ensure_virtme()
            print(json.dumps({k: str(v) for k, v in dataclasses.asdict(info).items()}, indent=2))
            _log(f"ensure took {time.monotonic() - t0:.1f} s")
            return 0
        command = list(args.command)
        if command and command[0] == "--":
            command = command[1:]
        if not command:
            parser.error("run needs a command after --")
        res = run_in_vm(command if len(command) > 1 else command[0], args.timeout, args.rwdir, cache_dir=args.cache_dir)
        sys.stdout.write(res.output)
        sys.stdout.flush()
        _log(f"boot {res.boot_s:.1f} s, total {res.total_s:.1f} s, rc {res.returncode}, files in {res.rwdir}")
        return res.returncode
    except VmError as exc:
        print(f"vmctl: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
