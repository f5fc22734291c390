#!/bin/busybox sh
# PID 1 of the vcan-run guest (see scripts/vcan-run; this file is packed into the
# initramfs as /init). It loads every module from the initramfs (the chroot has no
# /lib/modules for this kernel, so nothing can be auto-loaded later), builds the root
# as an overlay of the host's read-only 9p root with a tmpfs upper layer (so /tmp and
# $HOME are writable and thrown away), creates vcan0, runs the command the host wrote
# to the control share, writes its exit code there and powers off.
#
# Anything this script prints goes to the serial console, which vcan-run keeps as the
# guest log (shown on failure or with --verbose); the command's own stdout and stderr
# go to two virtio-serial ports that vcan-run forwards to its stdout and stderr.

/bin/busybox --install -s /bin
export PATH=/bin

CTL_MOUNTED=
fail() {
	echo "vcan-guest: $*"
	[ -n "$CTL_MOUNTED" ] && echo "$*" >/ctl/guest-failure
	poweroff -f
}

mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev

# modules.list is in dependency order (written by vcan-run from each module's depends=).
for m in $(cat /modules.list); do
	insmod "/modules/$m" || fail "insmod $m failed"
done

NINEP=trans=virtio,version=9p2000.L,msize=512000
mount -t 9p -o "$NINEP" vcanctl /ctl || fail "cannot mount the control share"
CTL_MOUNTED=1
# guest.conf sets SHARE (the writable results folder, at its host path) and HOST_NAME.
. /ctl/guest.conf

# No cache=loose: it made imports only ~10-20% faster here, and a host file edited during
# the run then read as a stale mix of old and new (SyntaxError: ... null bytes).
mount -t 9p -o "$NINEP,ro" hostroot /lower || fail "cannot mount the host root"
mount -t tmpfs -o mode=0755 tmpfs /rw
mkdir /rw/upper /rw/work
mount -t overlay overlay -o lowerdir=/lower,upperdir=/rw/upper,workdir=/rw/work /root \
	|| fail "cannot mount the overlay root"

R=/root
mount -t proc proc $R/proc
mount -t sysfs sysfs $R/sys
mount -t devtmpfs devtmpfs $R/dev
mkdir -p $R/dev/pts $R/dev/shm
mount -t devpts -o ptmxmode=0666 devpts $R/dev/pts
mount -t tmpfs -o mode=1777 tmpfs $R/dev/shm
mount -t tmpfs -o mode=0755 tmpfs $R/run
mkdir -p $R/run/vcan-run
mount --bind /ctl $R/run/vcan-run
mkdir -p "$R$SHARE"
mount -t 9p -o "$NINEP" vcanshare "$R$SHARE" || fail "cannot mount the share at $SHARE"

hostname "$HOST_NAME"
ip link set lo up
ip link add dev vcan0 type vcan || fail "ip link add dev vcan0 type vcan failed"
ip link set vcan0 up || fail "ip link set vcan0 up failed"

# The ports are named by vcan-run; their /dev names depend on the virtio probe order.
for p in /sys/class/virtio-ports/*; do
	case "$(cat "$p/name")" in
	vcan.stdout) OUT=/dev/${p##*/} ;;
	vcan.stderr) ERR=/dev/${p##*/} ;;
	esac
done
[ -n "$OUT" ] && [ -n "$ERR" ] || fail "virtio-serial ports for stdout/stderr not found"

# env -i: the command gets only the environment that cmd.sh exports.
env -i /bin/chroot $R /bin/sh /run/vcan-run/cmd.sh </dev/null >"$OUT" 2>"$ERR"
echo $? >/ctl/exit-code
sync
poweroff -f
