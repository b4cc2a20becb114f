# shellcheck shell=bash
# tests/vm/lib.sh: reusable parts of porter's throwaway-VM test runners.
#
# Sourced by tests/vcan/with-vcan and tests/vm/with-systemd (systemd as PID 1).
# It boots Debian's stock kernel under qemu with the host's filesystem shared by virtiofs;
# see docs/vcan.md and /work/shared/notes/vcan-vm.md for the why.
#
# Host side (functions, call in this order):
#   vm_ensure_tools              install qemu, busybox-static, xz-utils, virtiofsd if missing
#   vm_kernel_prepare            fetch + unpack the guest kernel into the cache (once)
#   vm_guest_prelude > FILE      guest-side helper functions; append a runner's own /init body
#   vm_initramfs_build FILE      build (or reuse) an initramfs with busybox, modules, FILE as /init
#   vm_job_create                per-run job dir ($VM_JOB), removed by vm_cleanup
#   vm_add_share TAG DIR [CACHE] [OPTS]  one virtiofsd per share (tag TAG in the guest)
#   vm_add_port NAME [FD]        a virtio-serial port named NAME whose output goes to FD
#   vm_run [KERNEL-ARGS...]      start virtiofsd(s), run qemu under a hard timeout, wait
#   vm_cleanup                   kill what was started (by PID), remove the job dir
#
# Knobs (set before calling; env names in parentheses are read by the runners):
#   VM_CACHE (PORTER_VM_CACHE)  cache dir, default /var/cache/porter-vm
#   VM_MODULES                  kernel modules to keep (plus their modules.dep dependencies)
#   VM_CPUS VM_MEM VM_ACCEL     2, 3G, tcg|kvm|icount
#   VM_TIMEOUT                  hard limit for qemu in seconds
#   VM_KERNEL_REFRESH=1         re-resolve linux-image-amd64 and rebuild the kernel cache
#   VM_KERNEL_PACKAGE (PORTER_VM_KERNEL_PACKAGE) pin a kernel package, e.g.
#                               linux-image-6.1.0-58-amd64 (default: what linux-image-amd64 names)
#   VM_APPEND (PORTER_VM_APPEND) extra kernel command line
#   VM_LOG_PREFIX               prefix of progress messages on stderr
#   VM_EXIT_RUNNER              exit code for failures of the runner itself (125)

VM_LOG_PREFIX=${VM_LOG_PREFIX:-porter-vm}
VM_EXIT_RUNNER=${VM_EXIT_RUNNER:-125}
VM_CACHE=${VM_CACHE:-${PORTER_VM_CACHE:-/var/cache/porter-vm}}
VM_CPUS=${VM_CPUS:-2}
VM_MEM=${VM_MEM:-3G}
VM_ACCEL=${VM_ACCEL:-tcg}
VM_TIMEOUT=${VM_TIMEOUT:-1200}
VM_VERBOSE=${VM_VERBOSE:-0}
VM_APPEND=${VM_APPEND:-${PORTER_VM_APPEND:-}}
VM_KERNEL_PACKAGE=${VM_KERNEL_PACKAGE:-${PORTER_VM_KERNEL_PACKAGE:-}}
# can_bcm: the broadcast manager, which python-can's periodic sends use (tests/canopen).
if [[ -z ${VM_MODULES+x} ]]; then
    VM_MODULES=(virtio_pci virtio_console virtiofs overlay can can_raw can_bcm vcan)
fi

# Filled in by the functions below (VM_KDIR, VM_KVER, VM_INITRD, VM_JOB are for the runners).
VM_PIDS=()          # processes started by us, killed by vm_cleanup
VM_READER_PIDS=()   # cat processes draining the output FIFOs
VM_FIFOS=()
VM_TMPS=()          # half-built cache entries, removed by vm_cleanup
VM_SHARES=()        # "tag|dir|cache|opts"
VM_PORTS=()         # "name|fifo"
if [[ -z ${VM_QEMU_EXTRA+x} ]]; then VM_QEMU_EXTRA=(); fi # more qemu arguments, for a runner
VM_JOB=
VM_KDIR=
VM_KVER=
VM_INITRD=
VM_VIRTIOFSD=
VM_VIRTIOFSD_FLAVOR=
VM_QEMU_PID=
VM_APT_UPDATED=0

vm_log() { printf '%s: %s\n' "$VM_LOG_PREFIX" "$*" >&2; }
vm_debug() { if [[ $VM_VERBOSE == 1 ]]; then vm_log "$@"; fi; }
vm_die() {
    vm_log "error: $*"
    exit "$VM_EXIT_RUNNER"
}

# ---------------------------------------------------------------- packages

vm_pkg_installed() {
    [[ $(dpkg-query -W -f='${db:Status-Status}' "$1" 2>/dev/null) == installed ]]
}

# apt-get with the settings a CI machine needs: no stdin, no questions, wait for the lock.
vm_apt() {
    DEBIAN_FRONTEND=noninteractive apt-get -q -o DPkg::Lock::Timeout=300 "$@" </dev/null
}

vm_apt_update() {
    if [[ $VM_APT_UPDATED == 1 ]]; then return 0; fi
    local log
    log=$(mktemp)
    vm_log "apt-get update"
    if ! vm_apt update >"$log" 2>&1; then
        tail -n 20 "$log" >&2
        rm -f "$log"
        vm_die "apt-get update failed"
    fi
    rm -f "$log"
    VM_APT_UPDATED=1
}

# vm_ensure_packages PKG...: install the missing ones (one apt-get update first).
vm_ensure_packages() {
    local missing=() p log
    for p in "$@"; do
        vm_pkg_installed "$p" || missing+=("$p")
    done
    if [[ ${#missing[@]} -eq 0 ]]; then return 0; fi
    [[ $(id -u) -eq 0 ]] || vm_die "need root to install: ${missing[*]}"
    vm_apt_update
    vm_log "installing ${missing[*]}"
    log=$(mktemp)
    if ! vm_apt install -y --no-install-recommends "${missing[@]}" >"$log" 2>&1; then
        tail -n 20 "$log" >&2
        rm -f "$log"
        vm_die "apt-get install ${missing[*]} failed"
    fi
    rm -f "$log"
}

# Finds virtiofsd: the C one that qemu <= 7.2 ships, or the Rust one (package virtiofsd).
vm_find_virtiofsd() {
    local c
    for c in /usr/lib/qemu/virtiofsd /usr/libexec/virtiofsd /usr/lib/virtiofsd; do
        if [[ -x $c ]]; then
            VM_VIRTIOFSD=$c
            if "$c" --help 2>&1 | grep -q -- '--shared-dir'; then
                VM_VIRTIOFSD_FLAVOR=rust
            else
                VM_VIRTIOFSD_FLAVOR=c
            fi
            return 0
        fi
    done
    return 1
}

vm_ensure_tools() {
    vm_ensure_packages qemu-system-x86 busybox-static xz-utils
    if ! vm_find_virtiofsd; then
        vm_ensure_packages virtiofsd
        vm_find_virtiofsd || vm_die "no virtiofsd found after installing it"
    fi
    command -v qemu-system-x86_64 >/dev/null || vm_die "qemu-system-x86_64 not found"
    [[ -x /bin/busybox ]] || vm_die "/bin/busybox not found"
}

# ---------------------------------------------------------------- guest kernel

# Name of the kernel image package linux-image-amd64 currently points at.
vm_kernel_package() {
    if [[ -n ${VM_KERNEL_PACKAGE:-} ]]; then
        printf '%s\n' "$VM_KERNEL_PACKAGE"
        return 0
    fi
    local pkg
    pkg=$(apt-cache depends linux-image-amd64 2>/dev/null |
        awk '$1 == "Depends:" && $2 ~ /^linux-image-/ { print $2; exit }')
    if [[ -z $pkg ]]; then
        vm_apt_update
        pkg=$(apt-cache depends linux-image-amd64 2>/dev/null |
            awk '$1 == "Depends:" && $2 ~ /^linux-image-/ { print $2; exit }')
    fi
    [[ -n $pkg ]] || vm_die "cannot resolve linux-image-amd64 with apt-cache depends"
    printf '%s\n' "$pkg"
}

# vm_module_closure MODDIR NAME...: relative paths of the modules and all their
# dependencies (from MODDIR/modules.dep), dependencies first; built-in ones are skipped.
vm_module_closure() {
    local moddir=$1
    shift
    awk -v want="$*" '
        function norm(s) { sub(/.*\//, "", s); sub(/\.ko(\.[a-z]+)?$/, "", s); gsub(/-/, "_", s); return s }
        function visit(m,    n, i, d) {
            if (m in done) return
            done[m] = 1
            if (!(m in path)) {
                if (m in builtin) return
                print "missing module: " m > "/dev/stderr"; bad = 1; return
            }
            n = split(deps[m], d, " ")
            for (i = 1; i <= n; i++) visit(norm(d[i]))
            print path[m]
        }
        FILENAME ~ /modules\.builtin$/ { builtin[norm($0)] = 1; next }
        {
            i = index($0, ":")
            p = substr($0, 1, i - 1)
            path[norm(p)] = p
            deps[norm(p)] = substr($0, i + 1)
        }
        END {
            n = split(want, w, " ")
            for (i = 1; i <= n; i++) visit(norm(w[i]))
            exit bad
        }
    ' "$moddir/modules.builtin" "$moddir/modules.dep"
}

# vm_extract_vmlinux BZIMAGE OUT: the ELF kernel inside a bzImage (xz payload), so qemu
# can boot it through its PVH entry and skip the in-guest decompression. Fails if the
# payload is not xz or the ELF has no PVH entry note (type 0x12).
vm_extract_vmlinux() {
    local bz=$1 out=$2 off
    while IFS=: read -r off _; do
        # (xz stops after the payload; tail's SIGPIPE must not count, hence no pipe)
        if xz -dc --single-stream < <(tail -c "+$((off + 1))" "$bz") >"$out" 2>/dev/null &&
            [[ $(head -c 4 "$out" | od -An -c | tr -d ' ') == '177ELF' ]]; then
            return 0
        fi
    done < <(LC_ALL=C grep -obUaP '\xfd7zXZ\x00' "$bz")
    rm -f "$out"
    return 1
}

# vm_kernel_build DIR PKG VER: download PKG, keep vmlinux/bzImage and the wanted modules.
vm_kernel_build() {
    local tmp=$1 pkg=$2 ver=$3 deb kver moddir rel
    (cd "$tmp" && vm_apt -qq -o APT::Sandbox::User=root download "$pkg" >download.log 2>&1) ||
        { cat "$tmp/download.log" >&2; return 1; }
    deb=$(echo "$tmp"/*.deb)
    [[ -f $deb ]] || return 1
    dpkg-deb -x "$deb" "$tmp/x" || return 1
    kver=$(cd "$tmp/x/lib/modules" && echo *)
    moddir=$tmp/x/lib/modules/$kver
    [[ -f $tmp/x/boot/vmlinuz-$kver && -d $moddir ]] || { vm_log "no kernel $kver in $deb"; return 1; }
    /bin/busybox depmod -b "$tmp/x" "$kver" || return 1
    vm_module_closure "$moddir" "${VM_MODULES[@]}" >"$tmp/modules.list" || return 1
    mkdir -p "$tmp/modules/lib/modules/$kver"
    while IFS= read -r rel; do
        mkdir -p "$tmp/modules/lib/modules/$kver/${rel%/*}" &&
            cp "$moddir/$rel" "$tmp/modules/lib/modules/$kver/$rel" || return 1
    done <"$tmp/modules.list"
    cp "$moddir/modules.builtin" "$tmp/modules/lib/modules/$kver/" || return 1
    # busybox modprobe wants plain .ko files (newer Debian kernels ship .ko.xz)
    find "$tmp/modules" -name '*.ko.xz' -exec xz -d {} + || return 1
    /bin/busybox depmod -b "$tmp/modules" "$kver" || return 1
    cp "$tmp/x/boot/vmlinuz-$kver" "$tmp/bzImage" || return 1
    vm_extract_vmlinux "$tmp/bzImage" "$tmp/vmlinux" || vm_log "no ELF vmlinux in the bzImage; booting the bzImage"
    printf '%s\n' "$kver" >"$tmp/kver"
    printf '%s %s\n' "$pkg" "$ver" >"$tmp/package"
    rm -rf "$tmp/x" "$deb" "$tmp/download.log" "$tmp/modules.list"
    touch "$tmp/complete"
}

# Sets VM_KDIR (cache entry with vmlinux, bzImage, modules/, kver) and VM_KVER.
vm_kernel_prepare() {
    local key link pkg ver name tmp
    key=$(printf '%s\n' "${VM_MODULES[@]}" | sort -u | sha256sum | cut -c1-12)
    link=$VM_CACHE/kernel-$key
    if [[ ${VM_KERNEL_REFRESH:-0} != 1 ]]; then
        if [[ -n ${VM_KERNEL_PACKAGE:-} ]]; then
            # pinned: any complete entry of that package will do, without asking apt
            for name in "$VM_CACHE/k-${VM_KERNEL_PACKAGE}_"*"-$key"; do
                [[ -f $name/complete ]] && link=$name && break
            done
        fi
        if [[ -f $link/complete && ( -z ${VM_KERNEL_PACKAGE:-} || $link != "$VM_CACHE/kernel-$key" ) ]]; then
            VM_KDIR=$(readlink -f "$link")
            VM_KVER=$(<"$VM_KDIR/kver")
            return 0
        fi
    fi
    mkdir -p "$VM_CACHE"
    pkg=$(vm_kernel_package)
    ver=$(apt-cache show --no-all-versions "$pkg" 2>/dev/null | awk '$1 == "Version:" { print $2; exit }')
    [[ -n $ver ]] || vm_die "apt-cache knows no version of $pkg"
    name=k-${pkg}_${ver//[^A-Za-z0-9.+~-]/_}-$key
    if [[ ! -f $VM_CACHE/$name/complete ]]; then
        vm_log "fetching guest kernel $pkg $ver into $VM_CACHE"
        # Build in a temp dir and rename at the end: an interrupted run leaves only .build.*,
        # which the next build ignores (and removes when older than a day).
        find "$VM_CACHE" -maxdepth 1 -name '.build.*' -mmin +1440 -exec rm -rf {} + 2>/dev/null || true
        tmp=$(mktemp -d "$VM_CACHE/.build.XXXXXX")
        VM_TMPS+=("$tmp")
        if ! vm_kernel_build "$tmp" "$pkg" "$ver"; then
            rm -rf "$tmp"
            vm_die "building the guest kernel cache failed"
        fi
        chmod 755 "$tmp"
        if ! mv -T "$tmp" "$VM_CACHE/$name" 2>/dev/null; then
            rm -rf "$tmp" # a concurrent run won the race
        fi
        [[ -f $VM_CACHE/$name/complete ]] || vm_die "kernel cache $VM_CACHE/$name is incomplete"
    fi
    ln -sfn "$name" "$VM_CACHE/.link.$$"
    mv -T "$VM_CACHE/.link.$$" "$link"
    if [[ ${VM_KERNEL_REFRESH:-0} == 1 ]]; then
        for tmp in "$VM_CACHE"/k-*-"$key"; do
            if [[ $tmp != "$VM_CACHE/$name" && -d $tmp ]]; then
                vm_log "removing the older ${tmp##*/}"
                rm -rf "$tmp"
            fi
        done
    fi
    VM_KDIR=$VM_CACHE/$name
    # shellcheck disable=SC2034 # for the runners
    VM_KVER=$(<"$VM_KDIR/kver")
    vm_debug "guest kernel $(<"$VM_KDIR/package") in $VM_KDIR"
}

# ---------------------------------------------------------------- initramfs

# Guest-side shell functions (busybox ash) for a runner's /init. Print them, append the
# runner's body. Kernel arguments porter.KEY=VALUE are read with g_arg KEY.
vm_guest_prelude() {
    cat <<'EOF'
#!/bin/sh
# generated by tests/vm/lib.sh
export PATH=/bin:/sbin
G_JOB_DIR=
g_log() { echo "porter-vm: $*"; }
g_fail() {
    g_log "FAILED: $*"
    if [ -n "$G_JOB_DIR" ] && [ -d "$G_JOB_DIR" ]; then echo "$*" >"$G_JOB_DIR/guest-error"; fi
    poweroff -f
}
g_arg() {
    # shellcheck disable=SC2013 # the words of the kernel command line
    for w in $(cat /proc/cmdline); do
        case $w in "porter.$1="*) echo "${w#*=}"; return 0 ;; esac
    done
    return 1
}
g_setup() {
    mount -t proc proc /proc
    mount -t sysfs sysfs /sys
    mount -t devtmpfs devtmpfs /dev
    exec </dev/console >/dev/console 2>&1
    G_JOB_DIR=
}
g_modprobe() {
    for m in "$@"; do modprobe "$m" || g_fail "modprobe $m"; done
}
# g_mount_share TAG DIR [MOUNT-OPTIONS]
g_mount_share() {
    mkdir -p "$2"
    i=0
    until mount -t virtiofs ${3:+-o "$3"} "$1" "$2"; do
        i=$((i + 1))
        [ $i -lt 50 ] || g_fail "mount virtiofs $1"
        usleep 20000
    done
}
# g_port NAME: the /dev node of the virtio-serial port NAME
g_port() {
    i=0
    while [ $i -lt 250 ]; do
        for p in /sys/class/virtio-ports/*; do
            if [ "$(cat "$p/name" 2>/dev/null)" = "$1" ] && [ -c "/dev/${p##*/}" ]; then
                echo "/dev/${p##*/}"
                return 0
            fi
        done
        i=$((i + 1))
        usleep 20000
    done
    g_fail "no virtio-serial port $1"
}
# g_api_mounts ROOT: fresh /proc /sys /dev /dev/pts /dev/shm /run for a chroot at ROOT
g_api_mounts() {
    mount -t proc proc "$1/proc"
    mount -t sysfs sysfs "$1/sys"
    mount -t devtmpfs devtmpfs "$1/dev"
    mkdir -p "$1/dev/pts" "$1/dev/shm"
    mount -t devpts -o gid=5,mode=620,ptmxmode=666 devpts "$1/dev/pts"
    mount -t tmpfs -o mode=1777,nosuid,nodev shm "$1/dev/shm"
    if [ -d "$1/run" ]; then mount -t tmpfs -o mode=755,nosuid,nodev run "$1/run"; fi
    for l in fd:/proc/self/fd stdin:/proc/self/fd/0 stdout:/proc/self/fd/1 stderr:/proc/self/fd/2; do
        [ -e "$1/dev/${l%%:*}" ] || ln -s "${l#*:}" "$1/dev/${l%%:*}"
    done
}
g_uptime() { cut -d' ' -f1 /proc/uptime; }
EOF
}

# vm_initramfs_build INIT: sets VM_INITRD to an uncompressed cpio holding busybox, the
# cached modules and INIT as /init. Cached by content.
vm_initramfs_build() {
    local init=$1 key out tmp a
    key=$( {
        cat "$init"
        printf '%s\n' "$VM_KDIR" "$(dpkg-query -W -f='${Version}' busybox-static)"
    } | sha256sum | cut -c1-16)
    out=$VM_CACHE/initrd-$key.cpio
    if [[ ! -f $out ]]; then
        find "$VM_CACHE" -maxdepth 1 -name 'initrd-*.cpio' -mtime +30 -delete 2>/dev/null || true
        tmp=$(mktemp -d "$VM_CACHE/.initrd.XXXXXX")
        VM_TMPS+=("$tmp")
        mkdir -p "$tmp"/root/{bin,dev,proc,sys,tmp,run,mnt,etc}
        ln -s bin "$tmp/root/sbin"
        cp /bin/busybox "$tmp/root/bin/busybox"
        for a in $(/bin/busybox --list); do
            [[ $a == busybox ]] || ln -s busybox "$tmp/root/bin/$a"
        done
        cp -a "$VM_KDIR/modules/lib" "$tmp/root/"
        install -m 0755 "$init" "$tmp/root/init"
        if ! (cd "$tmp/root" && find . | LC_ALL=C sort | /bin/busybox cpio -o -H newc >"$tmp/initrd.cpio" 2>/dev/null); then
            rm -rf "$tmp"
            vm_die "building the initramfs failed"
        fi
        mv -f "$tmp/initrd.cpio" "$out"
        rm -rf "$tmp"
    fi
    VM_INITRD=$out
}

# ---------------------------------------------------------------- per-run job

vm_job_create() {
    VM_JOB=$(mktemp -d /tmp/porter-vm.XXXXXX)
}

# vm_add_share TAG DIR [CACHE] [OPTS]: export DIR to the guest as virtiofs tag TAG.
# CACHE: virtiofsd's cache mode (auto). OPTS, comma-separated:
#   nosubmounts  do not announce the host's submounts (an overlayfs lower layer needs this:
#                overlayfs fails a lookup of an automount point with EREMOTE)
#   ro           make virtiofsd itself read-only where it can (the Rust virtiofsd); the guest
#                should mount the share with -o ro in any case
vm_add_share() {
    VM_SHARES+=("$1|$2|${3:-auto}|${4:-}")
}

# vm_add_port NAME [FD]: a virtio-serial port NAME; what the guest writes to it goes to FD
# (default 1) byte-exact. A FIFO in the job dir and a cat reader carry it.
vm_add_port() {
    local name=$1 fd=${2:-1} fifo
    fifo=$VM_JOB/port-$name
    mkfifo "$fifo"
    # Blocks in open() until qemu opens the FIFO for writing; ends at qemu's close.
    cat "$fifo" >&"$fd" &
    VM_READER_PIDS+=("$!")
    VM_FIFOS+=("$fifo")
    VM_PORTS+=("$name|$fifo")
}

vm_start_virtiofsd() {
    local tag=$1 dir=$2 cache=$3 opts=${4:-} sock=$VM_JOB/vfs-$1.sock log=$VM_JOB/virtiofsd-$1.log i
    local extra=()
    if [[ $VM_VIRTIOFSD_FLAVOR == rust ]]; then
        [[ ,$opts, == *,nosubmounts,* ]] || extra+=(--announce-submounts)
        [[ ,$opts, != *,ro,* ]] || extra+=(--readonly)
        "$VM_VIRTIOFSD" --socket-path="$sock" --shared-dir="$dir" --cache="$cache" \
            --sandbox=chroot "${extra[@]}" >"$log" 2>&1 </dev/null &
    else
        # (the C virtiofsd of qemu 7.2 has no read-only switch)
        [[ ,$opts, == *,nosubmounts,* ]] || extra+=(-o announce_submounts)
        "$VM_VIRTIOFSD" --socket-path="$sock" -o source="$dir" -o cache="$cache" \
            -o sandbox=chroot "${extra[@]}" >"$log" 2>&1 </dev/null &
    fi
    VM_PIDS+=("$!")
    for ((i = 0; i < 500; i++)); do
        [[ -S $sock ]] && return 0
        kill -0 "$!" 2>/dev/null || break
        sleep 0.01
    done
    cat "$log" >&2
    vm_die "virtiofsd for $dir did not start"
}

# vm_run [KERNEL-ARGS...]: boot the guest; returns qemu's exit status (124: timed out).
# The kernel console goes to $VM_JOB/console.log.
vm_run() {
    local kernel accel_args=() args=() s tag dir cache opts n=0 p name fifo rc=0
    for s in "${VM_SHARES[@]}"; do
        IFS='|' read -r tag dir cache opts <<<"$s"
        vm_start_virtiofsd "$tag" "$dir" "$cache" "$opts"
        args+=(-chardev "socket,id=vfs$n,path=$VM_JOB/vfs-$tag.sock"
            -device "vhost-user-fs-pci,queue-size=1024,chardev=vfs$n,tag=$tag")
        n=$((n + 1))
    done
    n=0
    # ioeventfd=off: a port write reaches the host chardev before the guest's write() returns,
    # also under KVM, so nothing is in flight when the guest powers off.
    args+=(-device 'virtio-serial-pci,id=vser0,ioeventfd=off')
    for p in "${VM_PORTS[@]}"; do
        IFS='|' read -r name fifo <<<"$p"
        args+=(-chardev "file,id=port$n,path=$fifo"
            -device "virtserialport,bus=vser0.0,chardev=port$n,name=$name")
        n=$((n + 1))
    done
    if [[ $VM_ACCEL == kvm ]]; then
        accel_args=(-accel kvm -cpu host)
    elif [[ $VM_ACCEL == icount ]]; then
        # qemu's instruction-count clock: one vCPU, every guest instruction 1 ns of guest time
        # (a 1-GIPS core), idle time skipped. The guest's timing no longer depends on the
        # host's load (docs/vcan.md); with 2 vCPUs and -icount the guest hangs at boot.
        accel_args=(-accel tcg,thread=single -icount shift=0,sleep=off -cpu max)
        VM_CPUS=1
    else
        accel_args=(-accel "tcg,thread=multi${PORTER_VM_TCG_OPTS:+,$PORTER_VM_TCG_OPTS}" -cpu max)
    fi
    kernel=$VM_KDIR/vmlinux
    [[ -f $kernel && ${PORTER_VM_BZIMAGE:-0} != 1 ]] || kernel=$VM_KDIR/bzImage
    timeout -k 5 "$VM_TIMEOUT" qemu-system-x86_64 \
        -nodefaults -no-user-config -display none -no-reboot \
        -machine q35 "${accel_args[@]}" -smp "$VM_CPUS" -m "$VM_MEM" \
        -object "memory-backend-memfd,id=mem,size=$VM_MEM,share=on" -numa node,memdev=mem \
        -chardev "file,id=con,path=$VM_JOB/console.log" -serial chardev:con \
        -kernel "$kernel" -initrd "$VM_INITRD" \
        -append "console=ttyS0 panic=-1 loglevel=4 rdinit=/init ${VM_APPEND:-} $*" \
        "${args[@]}" "${VM_QEMU_EXTRA[@]}" </dev/null >"$VM_JOB/qemu.log" 2>&1 &
    VM_QEMU_PID=$!
    VM_PIDS+=("$VM_QEMU_PID")
    wait "$VM_QEMU_PID" || rc=$?
    VM_QEMU_PID=
    vm_drain_ports
    return "$rc"
}

# Wait for the readers to pass on everything qemu wrote (however slowly their stdout takes
# it). A reader still blocked in open() because qemu failed before opening its FIFO is
# released by a transient writer, which adds no data.
vm_drain_ports() {
    local f fd pid alive
    while :; do
        alive=0
        for pid in "${VM_READER_PIDS[@]}"; do
            if kill -0 "$pid" 2>/dev/null; then alive=1; fi
        done
        [[ $alive == 1 ]] || break
        for f in "${VM_FIFOS[@]}"; do
            [[ -p $f ]] || continue
            exec {fd}<>"$f"
            exec {fd}>&-
        done
        sleep 0.02
    done
    for pid in "${VM_READER_PIDS[@]}"; do
        wait "$pid" 2>/dev/null || true
    done
    VM_READER_PIDS=()
}

# vm_console_tail [N]: the last N lines of the guest's console (and qemu's own messages).
vm_console_tail() {
    local n=${1:-40} f
    if [[ -s $VM_JOB/qemu.log ]]; then
        vm_log "qemu said:"
        tail -n 20 "$VM_JOB/qemu.log" >&2
    fi
    for f in "$VM_JOB"/virtiofsd-*.log; do
        if [[ -f $f ]] && grep -qiE 'error|fail' "$f"; then
            vm_log "${f##*/}:"
            tail -n 10 "$f" >&2
        fi
    done
    if [[ -s $VM_JOB/console.log ]]; then
        vm_log "last $n lines of the guest console:"
        tail -n "$n" "$VM_JOB/console.log" | tr -d '\r' >&2
    fi
}

# Kill (by PID) what was started, then remove the job dir. Safe to call more than once.
vm_cleanup() {
    local pid
    for pid in "${VM_PIDS[@]}" "${VM_READER_PIDS[@]}"; do
        kill "$pid" 2>/dev/null || true
    done
    for pid in "${VM_PIDS[@]}" "${VM_READER_PIDS[@]}"; do
        wait "$pid" 2>/dev/null || true
    done
    VM_PIDS=()
    VM_READER_PIDS=()
    for pid in "${VM_TMPS[@]}"; do rm -rf "$pid"; done
    VM_TMPS=()
    if [[ -n $VM_JOB && -d $VM_JOB && ${PORTER_VM_KEEP_JOB:-0} != 1 ]]; then
        rm -rf "$VM_JOB"
    elif [[ -n $VM_JOB && -d $VM_JOB ]]; then
        vm_log "kept job dir $VM_JOB"
    fi
    VM_JOB=
}
