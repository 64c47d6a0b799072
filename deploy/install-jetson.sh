#!/usr/bin/env bash
# Install drift-hil on the car's Jetson (Ubuntu 22.04, Python 3.10).
#
#   sudo deploy/install-jetson.sh [--secure] [--now] [--dry-run]
#
#   --secure   install the user/password + access-control Zenoh config
#              (deploy/zenoh/secure/agent.json5) and generate
#              /etc/drift-hil/usrpwd.txt with random passwords if it is missing.
#   --now      also start can0 and the agent (it starts disarmed).
#   --dry-run  print what would be done, change nothing (no root needed).
#
# What it does: apt packages (can-utils, iproute2, python3-venv), a system
# user "drift-hil", a venv in /opt/drift-hil/venv with this repository
# pip-installed into it, configs in /etc/drift-hil and /etc/default/drift-hil
# (an existing, possibly edited, config is kept and the new one is written
# next to it as *.new), the CAN kernel modules, the systemd units, and
# `systemctl enable can0.service vehicle-agent.service`.
# Re-running it upgrades the installed package and keeps the configs.
set -euo pipefail

readonly PREFIX=/opt/drift-hil
readonly VENV=$PREFIX/venv
readonly ETC=/etc/drift-hil
readonly UNIT_DIR=/etc/systemd/system
readonly SERVICE_USER=drift-hil
readonly APT_PACKAGES=(can-utils iproute2 python3-venv)

REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
readonly REPO
readonly DEPLOY=$REPO/deploy

secure=0
start_now=0
dry_run=0

usage() {
    sed -n '2,11p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'
}

die() {
    printf 'install-jetson: %s\n' "$*" >&2
    exit 1
}

# Run a command that changes the system, or print it under --dry-run.
run() {
    if ((dry_run)); then
        printf '+ %s\n' "$*"
    else
        "$@"
    fi
}

# Copy SRC to DEST with MODE, unless DEST exists and differs: then keep DEST
# and write DEST.new, so a re-install never clobbers a config edited on the car.
install_config() {
    local src=$1 dest=$2 mode=$3 group=$4
    [[ -f $src ]] || die "missing $src"
    if [[ -e $dest ]] && ! cmp -s "$src" "$dest"; then
        printf 'keeping edited %s; new version written to %s.new\n' "$dest" "$dest"
        dest=$dest.new
    fi
    run install -m "$mode" -o root -g "$group" "$src" "$dest"
}

install_file() {
    local src=$1 dest=$2 mode=$3
    [[ -f $src ]] || die "missing $src"
    run install -m "$mode" -o root -g root "$src" "$dest"
}

random_password() {
    head -c 24 /dev/urandom | base64 | tr -d '/+=' | head -c 24
}

# The Zenoh user/password dictionary for --secure: one "user:password" line
# per user named in the access-control rules. Generated once, never replaced.
write_dictionary() {
    local dest=$ETC/usrpwd.txt
    if [[ -e $dest ]]; then
        printf 'keeping existing %s\n' "$dest"
        return
    fi
    if ((dry_run)); then
        printf '+ write %s (ground-station, observer; mode 0640 root:%s)\n' "$dest" "$SERVICE_USER"
        return
    fi
    (
        umask 027
        printf 'ground-station:%s\nobserver:%s\n' "$(random_password)" "$(random_password)" >"$dest"
    )
    chown "root:$SERVICE_USER" "$dest"
    chmod 0640 "$dest"
    printf 'generated %s: copy the ground-station line into the laptop'"'"'s ground-station.json5\n' "$dest"
}

parse_args() {
    while (($#)); do
        case $1 in
            --secure) secure=1 ;;
            --now) start_now=1 ;;
            --dry-run) dry_run=1 ;;
            -h | --help)
                usage
                exit 0
                ;;
            *) die "unknown argument: $1 (see --help)" ;;
        esac
        shift
    done
}

check_host() {
    if ((!dry_run)) && ((EUID != 0)); then
        die "run as root (sudo $0), or with --dry-run"
    fi
    [[ -f $REPO/pyproject.toml ]] || die "no pyproject.toml in $REPO"
    if ! python3 -c 'import sys; sys.exit(sys.version_info < (3, 10))' 2>/dev/null; then
        die "python3 >= 3.10 is required (Ubuntu 22.04 ships 3.10)"
    fi
}

install_packages() {
    run apt-get update
    run env DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends "${APT_PACKAGES[@]}"
}

create_user() {
    if id -u "$SERVICE_USER" >/dev/null 2>&1; then
        return
    fi
    run useradd --system --home-dir /var/lib/drift-hil --no-create-home \
        --shell /usr/sbin/nologin "$SERVICE_USER"
}

install_venv() {
    run install -d -m 0755 "$PREFIX"
    if [[ ! -x $VENV/bin/python ]]; then
        run python3 -m venv "$VENV"
    fi
    run "$VENV/bin/pip" install --upgrade pip
    run "$VENV/bin/pip" install --upgrade "$REPO"
    install_file "$DEPLOY/README.md" "$PREFIX/README.md" 0644
}

install_configs() {
    run install -d -m 0750 -o root -g "$SERVICE_USER" "$ETC"
    if ((secure)); then
        install_config "$DEPLOY/zenoh/secure/agent.json5" "$ETC/agent.json5" 0640 "$SERVICE_USER"
        write_dictionary
    else
        install_config "$DEPLOY/zenoh/agent.json5" "$ETC/agent.json5" 0640 "$SERVICE_USER"
    fi
    install_config "$DEPLOY/env/drift-hil" /etc/default/drift-hil 0644 root
}

install_can() {
    local conf=/etc/modules-load.d/drift-hil-can.conf
    local modules=(can can_raw)
    install_file "$DEPLOY/modules-load.d/drift-hil-can.conf" "$conf" 0644
    # The Jetson's on-chip CAN controller; absent on other boards and with USB adapters.
    if modinfo mttcan >/dev/null 2>&1; then
        modules+=(mttcan)
        if ((dry_run)); then
            printf '+ append mttcan to %s\n' "$conf"
        else
            printf 'mttcan\n' >>"$conf"
        fi
    fi
    local module
    for module in "${modules[@]}"; do
        run modprobe "$module" || printf 'warning: modprobe %s failed\n' "$module" >&2
    done
    # the agent's CAN socket buffer: one second of the bus (net.core.rmem_max)
    install_file "$DEPLOY/sysctl.d/90-drift-hil-can.conf" /etc/sysctl.d/90-drift-hil-can.conf 0644
    run sysctl -p /etc/sysctl.d/90-drift-hil-can.conf
}

# Compile the numba kernels into the service's cache as the service user, so
# the agent's first start does not spend ~10 s compiling (see the unit's
# NUMBA_CACHE_DIR; /opt is read-only to the service).
warm_kernels() {
    local cache=/var/lib/drift-hil/numba-cache
    run install -d -m 0750 -o "$SERVICE_USER" -g "$SERVICE_USER" /var/lib/drift-hil "$cache"
    run runuser -u "$SERVICE_USER" -- env NUMBA_CACHE_DIR="$cache" "$VENV/bin/python" -m vehicle_agent.warmup
}

install_units() {
    install_file "$DEPLOY/systemd/can0.service" "$UNIT_DIR/can0.service" 0644
    install_file "$DEPLOY/systemd/vehicle-agent.service" "$UNIT_DIR/vehicle-agent.service" 0644
    run systemctl daemon-reload
    run systemctl enable can0.service vehicle-agent.service
    if ((start_now)); then
        run systemctl restart can0.service vehicle-agent.service
    fi
}

main() {
    parse_args "$@"
    check_host
    install_packages
    create_user
    install_venv
    install_configs
    install_can
    warm_kernels
    install_units
    printf 'done. Status: systemctl status can0 vehicle-agent; logs: journalctl -u vehicle-agent -f\n'
    if ((!start_now)); then
        printf 'start with: sudo systemctl start vehicle-agent (it starts disarmed)\n'
    fi
}

main "$@"
