"""Run a command on a machine with a real SocketCAN vcan0 and exit with its exit code.

Natively when the host kernel has vcan; otherwise inside a throw-away QEMU guest that
boots Debian's own kernel, sees the host's filesystem read-only over 9p (with a tmpfs
overlay on top), has vcan0 up and no network. See --help and scripts/vcan_guest/README.md.
Python 3 standard library only: it must run before any project dependency is installed.
"""

import argparse
import fcntl
import functools
import gzip
import hashlib
import lzma
import os
import re
import selectors
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

EXIT_NO_NATIVE_VCAN = 120
EXIT_SETUP_FAILED = 121
EXIT_TIMEOUT = 124
EXIT_GUEST_FAILED = 125

INIT_SCRIPT = Path(__file__).resolve().parent / "vcan_guest" / "init.sh"
CACHE_DIR = (
    Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "rigctl" / "vcan-guest"
)
# Installed on the host (can-utils so that commands in the guest find candump and
# friends through the 9p root). The kernel and busybox are only unpacked into the cache.
HOST_PACKAGES = ("qemu-system-x86", "can-utils")
# Loaded in /init together with everything they depend on (resolved from the .ko files).
GUEST_MODULES = (
    "virtio_pci", "virtio_console", "9pnet_virtio", "9p", "overlay",
    "can_raw", "can_bcm", "can_gw", "can_isotp", "vcan",
)  # fmt: skip
# Bump when the way the boot files are built changes; part of the cache key.
BUILD_FORMAT = 1
ARPHRD_CAN = 280
# Host-session variables that mean nothing inside the guest.
HOST_ONLY_ENV = {
    "DISPLAY", "WAYLAND_DISPLAY", "XAUTHORITY", "DBUS_SESSION_BUS_ADDRESS", "XDG_RUNTIME_DIR",
    "SSH_AUTH_SOCK", "SSH_AGENT_PID", "SSH_CONNECTION", "SSH_CLIENT", "SSH_TTY",
    "TMUX", "TMUX_PANE", "STY", "WINDOWID", "SHLVL", "OLDPWD", "PWD", "_",
}  # fmt: skip
CONSOLE_TAIL_BYTES = 16384
DEFAULT_SHARE = ".vcan-out"
# One vCPU: two made boot and a pytest run slower in every measurement here (TCG keeps
# the vCPUs in step, and qemu's 9p I/O thread needs one of the two host cores too).
DEFAULT_CPUS = 1

HELP_EPILOG = f"""\
The command runs natively when the host kernel has vcan (vcan0 exists and is up, or, as
root, `ip link add dev vcan0 type vcan` works). Otherwise it runs in a QEMU guest (TCG,
-cpu max, 2 GiB, no network) booting Debian's kernel; the host's / is shared read-only
over 9p under a tmpfs overlay, so the guest sees the same files and may write anywhere,
but only what it writes under --share reaches the host. The command keeps the caller's
working directory and environment (PATH gets $VIRTUAL_ENV/bin and the real Python
interpreter's directory first, to skip slow pyenv shims; VCAN_RUN_GUEST=1 is added); its
stdin is /dev/null, its stdout and stderr go to this program's stdout and stderr. Python
runs ~20x slower in the guest: run there only what needs a real SocketCAN.

One-time setup (as root; cached in {CACHE_DIR}): apt-get install qemu-system-x86 and
can-utils if missing; apt-get download the kernel linux-image-amd64 depends on and
busybox-static, unpack them (dpkg -x, not installed) and build an initramfs and an
uncompressed vmlinux. Delete the cache folder to pick up a newer kernel.

exit codes:
  N    the command's exit code (128+S when killed by signal S)
  {EXIT_NO_NATIVE_VCAN}  --native-only and the host has no usable vcan0
  {EXIT_SETUP_FAILED}  setup failed (installing, downloading or building the guest)
  {EXIT_TIMEOUT}  --timeout expired; the command or guest was killed
  {EXIT_GUEST_FAILED}  the guest failed: kernel panic, /init error, qemu error
  2    bad usage
"""


class SetupError(Exception):
    def __init__(self, step, why):
        super().__init__(f"setup failed at '{step}': {why}")


def log(message):
    print(f"vcan-run: {message}", file=sys.stderr, flush=True)


def run_step(step, argv, cwd=None):
    """Run one setup command quietly; on failure raise its most telling output line."""
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    try:
        proc = subprocess.run(
            argv,
            cwd=cwd,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
    except OSError as error:
        raise SetupError(step, f"{argv[0]}: {error.strerror}") from None
    if proc.returncode:
        lines = [line for line in proc.stdout.splitlines() if line.strip()]
        errors = [line for line in lines if line.startswith("E:")]
        why = (errors or lines or [f"exit status {proc.returncode}"])[-1]
        raise SetupError(step, f"`{shlex.join(argv)}` failed: {why}")
    return proc.stdout


@functools.cache
def apt_update():
    run_step("apt-get update", ["apt-get", "update"])


def apt_get(step, args, cwd=None):
    """apt-get ARGS; if it fails, refresh the package lists once (missing or stale) and retry."""
    try:
        return run_step(step, ["apt-get", *args], cwd=cwd)
    except SetupError:
        apt_update()
        return run_step(step, ["apt-get", *args], cwd=cwd)


# --- native ----------------------------------------------------------------------------


def native_vcan_ready():
    """True when vcan0 here is a real vcan and up; as root, create and raise it first."""
    dev = Path("/sys/class/net/vcan0")
    root = os.geteuid() == 0
    try:
        if not dev.exists() and root:
            subprocess.run(
                ["ip", "link", "add", "dev", "vcan0", "type", "vcan"],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        if not dev.exists() or int((dev / "type").read_text()) != ARPHRD_CAN:
            return False
        if not int((dev / "flags").read_text(), 16) & 1 and root:  # IFF_UP
            subprocess.run(
                ["ip", "link", "set", "vcan0", "up"],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        return bool(int((dev / "flags").read_text(), 16) & 1)
    except OSError:  # no `ip`, or vcan0 vanished meanwhile
        return False


def shell_status(returncode):
    return 128 - returncode if returncode < 0 else returncode


def run_native(command, timeout):
    try:
        return shell_status(subprocess.run(command, timeout=timeout).returncode)
    except subprocess.TimeoutExpired:
        log(f"timed out after {timeout:g} s; the command was killed")
        return EXIT_TIMEOUT
    except FileNotFoundError:
        log(f"{command[0]}: command not found")
        return 127
    except PermissionError:
        log(f"{command[0]}: permission denied")
        return 126


# --- guest setup -----------------------------------------------------------------------


def ensure_host_tools():
    if shutil.which("qemu-system-x86_64") and shutil.which("candump"):
        return
    step = "install " + " ".join(HOST_PACKAGES)
    if os.geteuid() != 0:
        raise SetupError(
            step, "qemu-system-x86_64 or candump is missing and only root can apt-get install them"
        )
    log(f"installing {' '.join(HOST_PACKAGES)} (once)")
    apt_get(step, ["install", "-y", "--no-install-recommends", *HOST_PACKAGES])


def kernel_package():
    """The linux-image-*-amd64 package that Debian's linux-image-amd64 depends on."""
    for refreshed in (False, True):
        if refreshed:
            apt_update()
        out = subprocess.run(
            ["apt-cache", "depends", "linux-image-amd64"],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        ).stdout
        match = re.search(r"^\s*Depends: (linux-image-[\w.+-]+-amd64)$", out, re.M)
        if match:
            return match.group(1)
    raise SetupError(
        "resolve the kernel package",
        "apt-cache shows no linux-image-*-amd64 dependency of linux-image-amd64",
    )


def cached_deb(debs, package):
    """The cached .deb of PACKAGE, downloaded (not installed) if it is not there yet."""
    found = sorted(debs.glob(f"{package}_*.deb"))
    if not found:
        log(f"downloading {package} (once)")
        apt_get(f"download {package}", ["download", package], cwd=debs)
        found = sorted(debs.glob(f"{package}_*.deb"))
    if not found:
        raise SetupError(f"download {package}", f"apt-get left no {package}_*.deb in {debs}")
    return found[-1]


def extract_vmlinux(vmlinuz):
    """Like the kernel's scripts/extract-vmlinux: inflate the compressed payload that
    follows the bzImage's decompressor stub; booting it skips ~3 s of decompression
    under TCG. Debian compresses with xz (gzip kept for other kernels)."""
    for magic, inflate in (
        (b"\xfd7zXZ\x00", lambda data: lzma.LZMADecompressor().decompress(data)),
        (b"\x1f\x8b\x08", lambda data: zlib.decompressobj(31).decompress(data)),
    ):
        start = vmlinuz.find(magic)
        while start != -1:
            try:
                image = inflate(vmlinuz[start:])
            except (lzma.LZMAError, zlib.error):
                image = b""
            if image.startswith(b"\x7fELF"):
                return image
            start = vmlinuz.find(magic, start + 1)
    raise SetupError("extract vmlinux", "no xz or gzip payload holding an ELF kernel in vmlinuz")


def module_load_order(moddir):
    """GUEST_MODULES and their dependencies, dependencies first. The package has no
    modules.dep (depmod runs at install time), so read each module's depends= tag."""
    files = {ko.name[:-3].replace("-", "_"): ko for ko in moddir.rglob("*.ko")}
    builtin_file = moddir / "modules.builtin"
    builtin = (
        {Path(line).name[:-3].replace("-", "_") for line in builtin_file.read_text().split()}
        if builtin_file.exists()
        else set()
    )
    order = []

    def visit(name):
        if name in order or name in builtin:
            return
        if name not in files:
            raise SetupError("pick kernel modules", f"{name}.ko is not in the kernel package")
        tag = re.search(rb"(?:^|\0)depends=([^\0]*)\0", files[name].read_bytes())
        for dep in tag.group(1).decode().split(",") if tag else []:
            if dep:
                visit(dep.replace("-", "_"))
        order.append(name)

    for name in GUEST_MODULES:
        visit(name)
    return [files[name] for name in order]


def cpio_newc(entries):
    """A cpio archive in the 'newc' format the kernel unpacks as initramfs.
    entries: (path, mode, data, (rdev_major, rdev_minor))."""
    out = bytearray()
    for ino, (path, mode, data, (major, minor)) in enumerate(
        [*entries, ("TRAILER!!!", 0, b"", (0, 0))], 1
    ):
        name = path.encode() + b"\0"
        fields = (ino, mode, 0, 0, 1, 0, len(data), 0, 0, major, minor, len(name), 0)
        out += b"070701" + "".join(f"{field:08x}" for field in fields).encode() + name
        out += b"\0" * (-len(out) % 4) + data
        out += b"\0" * (-len(out) % 4)
    return bytes(out)


def build_initramfs(busybox, modules):
    directory, node = 0o040755, (0, 0)
    entries = [
        (name, directory, b"", node)
        for name in ("bin", "dev", "proc", "sys", "ctl", "lower", "rw", "root", "modules")
    ]
    entries += [
        ("dev/console", 0o020600, b"", (5, 1)),  # init's stdio before devtmpfs is mounted
        ("bin/busybox", 0o100755, busybox.read_bytes(), node),
        ("init", 0o100755, INIT_SCRIPT.read_bytes(), node),
        ("modules.list", 0o100644, "".join(f"{ko.name}\n" for ko in modules).encode(), node),
    ]
    entries += [(f"modules/{ko.name}", 0o100644, ko.read_bytes(), node) for ko in modules]
    return gzip.compress(cpio_newc(entries), mtime=0)


def boot_key():
    recipe = INIT_SCRIPT.read_bytes() + repr((GUEST_MODULES, BUILD_FORMAT)).encode()
    return hashlib.sha256(recipe).hexdigest()[:12]


def guest_boot_files():
    """(vmlinux, initramfs) from the cache, building them (and installing qemu) if needed.
    Cached as boot-<kernel version>-<hash of /init and the module list>/."""
    ensure_host_tools()
    key = boot_key()
    try:
        CACHE_DIR.mkdir(parents=True, exist_ok=True)
        with open(CACHE_DIR / ".lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # two runs must not build at once
            ready = sorted(CACHE_DIR.glob(f"boot-*-{key}"), key=lambda path: path.stat().st_mtime)
            if not ready:
                ready = [build_boot_dir(key)]
    except OSError as error:  # unwritable cache, full disk, ...
        raise SetupError("prepare the cache", f"{error.filename}: {error.strerror}") from None
    return ready[-1] / "vmlinux", ready[-1] / "initramfs.gz"


def build_boot_dir(key):
    debs = CACHE_DIR / "debs"
    debs.mkdir(exist_ok=True)
    kernel_debs = sorted(debs.glob("linux-image-*.deb"))
    kernel_deb = kernel_debs[-1] if kernel_debs else cached_deb(debs, kernel_package())
    busybox_deb = cached_deb(debs, "busybox-static")
    log(f"building the guest kernel and initramfs from {kernel_deb.name} (once)")
    with tempfile.TemporaryDirectory(dir=CACHE_DIR, prefix="build-") as tmp:
        tmp = Path(tmp)
        run_step("unpack the kernel", ["dpkg", "-x", str(kernel_deb), str(tmp / "kernel")])
        run_step("unpack busybox", ["dpkg", "-x", str(busybox_deb), str(tmp / "busybox")])
        vmlinuz = next((tmp / "kernel" / "boot").glob("vmlinuz-*"), None)
        if vmlinuz is None:
            raise SetupError("unpack the kernel", f"{kernel_deb.name} has no boot/vmlinuz-*")
        version = vmlinuz.name.removeprefix("vmlinuz-")
        modules = module_load_order(tmp / "kernel" / "lib" / "modules" / version)
        staging = tmp / "boot"
        staging.mkdir()
        (staging / "vmlinux").write_bytes(extract_vmlinux(vmlinuz.read_bytes()))
        (staging / "initramfs.gz").write_bytes(
            build_initramfs(tmp / "busybox" / "bin" / "busybox", modules)
        )
        for stale in CACHE_DIR.glob("boot-*"):  # built from an older /init or module list
            shutil.rmtree(stale)
        boot = CACHE_DIR / f"boot-{version}-{key}"
        staging.rename(boot)  # atomic: a boot dir is either complete or absent
    return boot


# --- guest run -------------------------------------------------------------------------


def guest_path(env):
    """PATH for the guest: $VIRTUAL_ENV/bin, then the real directory of the python3 that
    PATH finds if that is a pyenv shim (each shim costs ~4 s per start under TCG)."""
    path = env.get("PATH", os.defpath).split(os.pathsep)
    first = []
    if env.get("VIRTUAL_ENV"):
        first.append(os.path.join(env["VIRTUAL_ENV"], "bin"))
    python = shutil.which("python3", path=os.pathsep.join(path))
    if python and Path(python).parent.name == "shims":
        real = subprocess.run(
            [python, "-c", "import sys; print(sys.executable)"],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        ).stdout
        if real.strip():
            first.append(os.path.dirname(real.strip()))
    return os.pathsep.join(dict.fromkeys(first + path))  # de-duplicated, order kept


def command_script(command, cwd, env):
    """The script the guest's /bin/sh runs in the chroot: environment, cwd, command."""
    lines = ["# Generated by scripts/vcan-run."]
    lines += [
        f"export {name}={shlex.quote(value)}"
        for name, value in sorted(env.items())
        if re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name)
    ]
    no_cwd = f"vcan-run: cannot enter {cwd} in the guest"
    lines.append(
        f"cd {shlex.quote(cwd)} || {{ echo {shlex.quote(no_cwd)} >&2; exit {EXIT_GUEST_FAILED}; }}"
    )
    lines.append(f"exec {shlex.join(command)}")
    return "\n".join(lines) + "\n"


def qemu_argv(vmlinux, initramfs, cpus, ctl, share, sockets):
    def opt(path):  # a comma inside a qemu option value is written twice
        return str(path).replace(",", ",,")

    ninep = "security_model=none"
    argv = [
        "qemu-system-x86_64", "-accel", "tcg,thread=multi", "-cpu", "max", "-m", "2048",
        "-smp", str(cpus), "-nographic", "-nodefaults", "-serial", "stdio", "-no-reboot",
        "-nic", "none", "-kernel", str(vmlinux), "-initrd", str(initramfs),
        # Under TCG, pci=noacpi saves ~0.7 s (PCI interrupt links are slow to set up
        # through ACPI) and cryptomgr.notests ~0.4 s (the crypto self-tests).
        "-append", "console=ttyS0 quiet loglevel=3 panic=-1 pci=noacpi cryptomgr.notests",
        # remap: the host's / spans several filesystems, whose inode numbers collide.
        "-virtfs", f"local,path=/,mount_tag=hostroot,{ninep},readonly=on,multidevs=remap",
        "-virtfs", f"local,path={opt(ctl)},mount_tag=vcanctl,{ninep}",
        "-virtfs", f"local,path={opt(share)},mount_tag=vcanshare,{ninep}",
        "-device", "virtio-serial-pci,id=vser",
    ]  # fmt: skip
    for nr, (name, path) in enumerate(sockets.items(), 1):
        argv += [
            "-chardev", f"socket,id={name},path={opt(path)}",
            "-device", f"virtserialport,bus=vser.0,nr={nr},chardev={name},name=vcan.{name}",
        ]  # fmt: skip
    return argv


def pump(qemu, listeners, console, verbose, deadline):
    """Forward the guest's stdout/stderr ports to ours and keep the serial console (kernel
    and /init messages) in CONSOLE. Returns False if the deadline passed first."""
    selector = selectors.DefaultSelector()
    selector.register(qemu.stdout, selectors.EVENT_READ, "console")
    for listener, sink in listeners:
        selector.register(listener, selectors.EVENT_READ, ("listen", sink))
    while any(key.data[0] != "listen" for key in selector.get_map().values()):
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return False
        for key, _ in selector.select(remaining):
            if key.data[0] == "listen":  # qemu connects once to each port's socket
                selector.unregister(key.fileobj)
                connection, _ = key.fileobj.accept()
                selector.register(connection, selectors.EVENT_READ, ("port", key.data[1]))
                continue
            data = os.read(key.fileobj.fileno(), 65536)
            if not data:
                selector.unregister(key.fileobj)
            elif key.data == "console":
                console += data
                del console[:-CONSOLE_TAIL_BYTES]
                if verbose:
                    sys.stderr.buffer.write(data)
                    sys.stderr.flush()
            else:
                key.data[1].write(data)
                key.data[1].flush()
    return True


def run_guest(args, share, why):
    vmlinux, initramfs = guest_boot_files()
    log(f"running the command in a QEMU guest ({why})")
    env = {name: value for name, value in os.environ.items() if name not in HOST_ONLY_ENV}
    env["PATH"] = guest_path(env)
    env["VCAN_RUN_GUEST"] = "1"
    with tempfile.TemporaryDirectory(prefix="vcan-run-") as ctl:
        ctl = Path(ctl)
        (ctl / "cmd.sh").write_text(command_script(args.command, os.getcwd(), env))
        (ctl / "guest.conf").write_text(
            f"SHARE={shlex.quote(share)}\nHOST_NAME={shlex.quote(socket.gethostname())}\n"
        )
        sockets = {"stdout": ctl / "stdout.sock", "stderr": ctl / "stderr.sock"}
        listeners = []
        for name, sink in (("stdout", sys.stdout.buffer), ("stderr", sys.stderr.buffer)):
            listener = socket.socket(socket.AF_UNIX)
            listener.bind(str(sockets[name]))
            listener.listen(1)
            listeners.append((listener, sink))
        console = bytearray()
        sys.stdout.flush()
        qemu = subprocess.Popen(
            qemu_argv(vmlinux, initramfs, args.cpus, ctl, share, sockets),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        try:
            deadline = time.monotonic() + args.timeout
            finished = pump(qemu, listeners, console, args.verbose, deadline)
        finally:
            if qemu.poll() is None:
                qemu.kill()
            qemu.wait()
        if not finished:
            log(f"timed out after {args.timeout:g} s; the guest was killed")
            return EXIT_TIMEOUT
        exit_code = ctl / "exit-code"
        if exit_code.exists() and exit_code.read_text().strip().isdigit():
            return int(exit_code.read_text())
        failure = ctl / "guest-failure"
        reason = (
            failure.read_text().strip()
            if failure.exists()
            else "it stopped without an exit code (kernel panic or qemu error; "
            f"qemu exit status {qemu.returncode})"
        )
        if not args.verbose:
            log("guest console (tail):")
            sys.stderr.buffer.write(bytes(console[-4000:]))
        log(f"guest failed: {reason}")
        return EXIT_GUEST_FAILED


# --- main ------------------------------------------------------------------------------


def parse_args(argv):
    parser = argparse.ArgumentParser(
        prog="vcan-run",
        usage="%(prog)s [options] -- CMD [ARGS...]",
        description="Run CMD where a real SocketCAN vcan0 exists and exit with its exit code.",
        epilog=HELP_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    where = parser.add_mutually_exclusive_group()
    where.add_argument(
        "--guest", action="store_true", help="use the QEMU guest even if the host has vcan"
    )
    where.add_argument(
        "--native-only",
        action="store_true",
        help=f"never use the guest: exit {EXIT_NO_NATIVE_VCAN} if the host has no vcan",
    )
    parser.add_argument(
        "--share",
        metavar="DIR",
        type=Path,
        default=Path(DEFAULT_SHARE),
        help="folder (created if missing) that the guest can write to, at the same absolute "
        f"path; every other write in the guest is discarded (default: ./{DEFAULT_SHARE})",
    )
    parser.add_argument(
        "--timeout",
        metavar="SECONDS",
        type=float,
        default=1200,
        help=f"kill the command (or the guest, boot included) after this long and exit "
        f"{EXIT_TIMEOUT} (default: 1200)",
    )
    parser.add_argument(
        "--cpus",
        metavar="N",
        type=int,
        default=DEFAULT_CPUS,
        help=f"guest CPUs (default: {DEFAULT_CPUS})",
    )
    parser.add_argument(
        "--setup-only",
        action="store_true",
        help="only install, download and build what the guest needs, then exit 0",
    )
    parser.add_argument(
        "-v",
        "--verbose",
        action="store_true",
        help="show the guest's serial console (firmware, kernel, /init) on stderr",
    )
    split = argv.index("--") if "--" in argv else len(argv)
    args = parser.parse_args(argv[:split])
    args.command = argv[split + 1 :]
    if not args.command and not args.setup_only:
        parser.error("no command given after --")
    return args


def main(argv):
    args = parse_args(argv)
    # SIGTERM becomes SystemExit, so that the guest is killed on the way out.
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    try:
        if args.setup_only:
            guest_boot_files()
            return 0
        share = args.share.resolve()
        try:
            share.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise SetupError("create the share folder", f"{share}: {error.strerror}") from None
        if not args.guest and native_vcan_ready():
            return run_native(args.command, args.timeout)
        if args.native_only:
            log("the host has no usable vcan0 (no vcan in its kernel, or not root to create it)")
            return EXIT_NO_NATIVE_VCAN
        why = "--guest" if args.guest else "no vcan on the host"
        return run_guest(args, str(share), why)
    except SetupError as error:
        log(str(error))
        return EXIT_SETUP_FAILED
    except KeyboardInterrupt:
        return 128 + signal.SIGINT
    except BrokenPipeError:  # our reader went away (`vcan-run -- cmd | head`)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no flush error at exit
        return 128 + signal.SIGPIPE


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
