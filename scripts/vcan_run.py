"""Run a command on a machine with a real SocketCAN vcan0 and exit with its exit code.

Natively when the host kernel has vcan; otherwise inside a throw-away QEMU guest that
boots Debian's own kernel, sees the host's filesystem read-only over 9p (with a tmpfs
overlay on top), has vcan0 up and no network. See --help and scripts/vcan_guest/README.md.
Python 3 standard library only: it must run before any project dependency is installed.

scripts/vcan-run is the command; this module holds the code. The top part is pure (what
the guest is told to run, qemu's command line, the initramfs, which .deb and kernel
modules to use, how statuses map), tested in tests/test_vcan_run.py without booting
anything; the "setup" and "run" parts below it do the I/O (apt, dpkg, qemu, sockets).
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
import string
import subprocess
import sys
import tempfile
import time
import zlib
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import BinaryIO, NamedTuple

EXIT_NO_NATIVE_VCAN = 120
EXIT_SETUP_FAILED = 121
EXIT_TIMEOUT = 124
EXIT_GUEST_FAILED = 125

INIT_SCRIPT = Path(__file__).resolve().parent / "vcan_guest" / "init.sh"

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
# The versioned kernel package (linux-image-amd64 is only the metapackage pointing at it).
KERNEL_PACKAGE = r"linux-image-[\w.+-]+-amd64"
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


def cache_dir(environ: Mapping[str, str], home: Path) -> Path:
    """Where the downloaded .debs and the built boot files are kept."""
    return Path(environ.get("XDG_CACHE_HOME") or home / ".cache") / "rigctl" / "vcan-guest"


CACHE_DIR = cache_dir(os.environ, Path.home())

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
    def __init__(self, step: str, why: str) -> None:
        super().__init__(f"setup failed at '{step}': {why}")


def log(message: str) -> None:
    print(f"vcan-run: {message}", file=sys.stderr, flush=True)


# --- pure: command line ----------------------------------------------------------------


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    """The options before `--`; everything after it is the command, taken as is (so the
    command's own options are never read as vcan-run's). Bad usage exits 2."""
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
    argv = list(argv)
    split = argv.index("--") if "--" in argv else len(argv)
    args = parser.parse_args(argv[:split])
    args.command = argv[split + 1 :]
    if not args.command and not args.setup_only:
        parser.error("no command given after --")
    return args


# --- pure: exit statuses ---------------------------------------------------------------


def shell_status(returncode: int) -> int:
    """subprocess's returncode as a shell reports it: -S (killed by signal S) is 128+S."""
    return 128 - returncode if returncode < 0 else returncode


def guest_status(
    exit_code: str | None, failure: str | None, qemu_status: int
) -> tuple[int, str | None]:
    """(status, why the guest failed or None) of a guest that stopped before the deadline,
    from what /init left in the control share: the exit-code file (the chroot shell's $?,
    already 128+S for a signal) or, without one, the guest-failure file."""
    if exit_code is not None and re.fullmatch(r"[0-9]+", exit_code.strip()):
        return int(exit_code), None
    if failure is not None:
        return EXIT_GUEST_FAILED, failure.strip()
    return EXIT_GUEST_FAILED, (
        "it stopped without an exit code (kernel panic or qemu error; "
        f"qemu exit status {qemu_status})"
    )


def step_failure(output: str, returncode: int) -> str:
    """The most telling line of a failed setup command: apt's last "E:" line, else its last
    non-blank line."""
    lines = [line for line in output.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("E:")]
    return (errors or lines or [f"exit status {returncode}"])[-1]


# --- pure: what the guest runs ---------------------------------------------------------


def guest_path(path: str, virtual_env: str | None, real_python_dir: str | None) -> str:
    """PATH for the guest: $VIRTUAL_ENV/bin, then the real directory of the python3 behind
    a pyenv shim (each shim costs ~4 s per start under TCG), then PATH, de-duplicated."""
    first = [os.path.join(virtual_env, "bin")] if virtual_env else []
    if real_python_dir:
        first.append(real_python_dir)
    return os.pathsep.join(dict.fromkeys(first + path.split(os.pathsep)))


def guest_env(environ: Mapping[str, str], path: str) -> dict[str, str]:
    """The command's environment in the guest: the caller's, less what only means something
    in the host's session, with PATH and VCAN_RUN_GUEST=1 set."""
    env = {name: value for name, value in environ.items() if name not in HOST_ONLY_ENV}
    env["PATH"] = path
    env["VCAN_RUN_GUEST"] = "1"
    return env


def command_script(command: Sequence[str], cwd: str, env: Mapping[str, str]) -> bytes:
    """cmd.sh, the script the guest's /bin/sh runs in the chroot (started with an empty
    environment): export ENV, cd to CWD, exec COMMAND, each word quoted so that it arrives
    byte for byte. Names a shell cannot export are left out. Encoded with os.fsencode: an
    argument that is not UTF-8 reached us surrogate-escaped and must leave as its bytes."""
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
    return os.fsencode("\n".join(lines) + "\n")


def guest_conf(share: str, host_name: str) -> bytes:
    """guest.conf, which /init sources: SHARE (mounted at the same path) and HOST_NAME."""
    return os.fsencode(f"SHARE={shlex.quote(share)}\nHOST_NAME={shlex.quote(host_name)}\n")


def qemu_argv(
    vmlinux: Path, initramfs: Path, cpus: int, ctl: Path, share: str, sockets: Mapping[str, Path]
) -> list[str]:
    """qemu's command line. SOCKETS maps a port name to the Unix socket qemu connects it to;
    /init finds the ports by their names, vcan.<name>, and the shares by their mount tags."""

    def opt(path: Path | str) -> str:  # a comma inside a qemu option value is written twice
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


# --- pure: which .deb ------------------------------------------------------------------


class Deb(NamedTuple):
    package: str
    version: str
    arch: str


def parse_deb_name(name: str) -> Deb | None:
    """PACKAGE_VERSION_ARCH.deb as apt-get download names it (an epoch's ':' as %3a)."""
    match = re.fullmatch(r"([^_]+)_([^_]+)_([^_]+)\.deb", name)
    if not match:
        return None
    package, version, arch = match.groups()
    return Deb(package, version.replace("%3a", ":"), arch)


def _order(char: str) -> int:
    """dpkg's weight of one character of a version's non-digit part (of the end of it for
    ""): '~' sorts before everything, even the end, and letters before other characters."""
    if not char or char in string.digits:
        return 0
    if char in string.ascii_letters:
        return ord(char)
    return -1 if char == "~" else ord(char) + 256


def _compare_part(a: str, b: str) -> int:
    """dpkg's verrevcmp: alternate non-digit runs (by _order) and digit runs (as numbers)."""
    i = j = 0
    while i < len(a) or j < len(b):
        while (i < len(a) and a[i] not in string.digits) or (
            j < len(b) and b[j] not in string.digits
        ):
            ac, bc = _order(a[i : i + 1]), _order(b[j : j + 1])
            if ac != bc:
                return ac - bc
            i, j = i + 1, j + 1
        start_a, start_b = i, j
        while i < len(a) and a[i] in string.digits:
            i += 1
        while j < len(b) and b[j] in string.digits:
            j += 1
        diff = int(a[start_a:i] or 0) - int(b[start_b:j] or 0)
        if diff:
            return diff
    return 0


def _split_version(version: str) -> tuple[int, str, str]:
    """[epoch:]upstream[-revision] as dpkg splits it: the epoch ends at the first ':', the
    revision starts after the last '-'."""
    epoch, _, rest = version.partition(":") if ":" in version else ("0", "", version)
    upstream, _, revision = rest.rpartition("-") if "-" in rest else (rest, "", "")
    return int(epoch), upstream, revision


def compare_versions(a: str, b: str) -> int:
    """<0, 0 or >0 as Debian version A is older than, equal to or newer than B, in the
    order of `dpkg --compare-versions`."""
    epoch_a, upstream_a, revision_a = _split_version(a)
    epoch_b, upstream_b, revision_b = _split_version(b)
    return (
        epoch_a - epoch_b
        or _compare_part(upstream_a, upstream_b)
        or _compare_part(revision_a, revision_b)
    )


def newest_deb(names: Iterable[str], package: str) -> str | None:
    """The file name of the newest .deb among NAMES whose package name matches the regex
    PACKAGE; None if there is none. With several packages (two kernel ABIs), the package
    version decides."""
    debs = [
        (deb, name)
        for name in names
        if (deb := parse_deb_name(name)) and re.fullmatch(package, deb.package)
    ]
    if not debs:
        return None
    version_key = functools.cmp_to_key(compare_versions)
    return max(debs, key=lambda pair: version_key(pair[0].version))[1]


def kernel_package_of(apt_cache_depends: str) -> str | None:
    """The versioned kernel package in `apt-cache depends linux-image-amd64`'s output."""
    match = re.search(rf"^\s*Depends: ({KERNEL_PACKAGE})$", apt_cache_depends, re.M)
    return match.group(1) if match else None


# --- pure: the boot files --------------------------------------------------------------


def boot_key(init_script: bytes) -> str:
    """The part of the boot folder's name that changes with /init, the module list or
    BUILD_FORMAT, so that a change to any of them builds anew."""
    recipe = init_script + repr((GUEST_MODULES, BUILD_FORMAT)).encode()
    return hashlib.sha256(recipe).hexdigest()[:12]


def module_name(file_name: str) -> str:
    """foo-bar.ko -> foo_bar: the kernel treats '-' and '_' in module names alike."""
    return file_name.removesuffix(".ko").replace("-", "_")


def modinfo_depends(ko: bytes) -> list[str]:
    """The module names in a .ko's depends= tag (its .modinfo section)."""
    tag = re.search(rb"(?:^|\0)depends=([^\0]*)\0", ko)
    return [module_name(dep) for dep in tag.group(1).decode().split(",") if dep] if tag else []


def load_order(
    wanted: Iterable[str], depends: Callable[[str], list[str] | None], builtin: set[str]
) -> list[str]:
    """WANTED and what they depend on, dependencies first, each once, without the modules
    built into the kernel. DEPENDS(name) is a module's dependencies, or None if the kernel
    package has no such module (a setup error)."""
    order: list[str] = []

    def visit(name: str) -> None:
        if name in order or name in builtin:
            return
        deps = depends(name)
        if deps is None:
            raise SetupError("pick kernel modules", f"{name}.ko is not in the kernel package")
        for dep in deps:
            visit(dep)
        order.append(name)

    for name in wanted:
        visit(name)
    return order


def extract_vmlinux(vmlinuz: bytes) -> bytes:
    """Like the kernel's scripts/extract-vmlinux: inflate the compressed payload that
    follows the bzImage's decompressor stub; booting it skips ~3 s of decompression
    under TCG. Debian compresses with xz (gzip kept for other kernels)."""
    inflaters: tuple[tuple[bytes, Callable[[bytes], bytes]], ...] = (
        (b"\xfd7zXZ\x00", lambda data: lzma.LZMADecompressor().decompress(data)),
        (b"\x1f\x8b\x08", lambda data: zlib.decompressobj(31).decompress(data)),
    )
    for magic, inflate in inflaters:
        start = vmlinuz.find(magic)
        while start != -1:  # the magic bytes may also occur by chance before the payload
            try:
                image = inflate(vmlinuz[start:])
            except (lzma.LZMAError, zlib.error):
                image = b""
            if image.startswith(b"\x7fELF"):
                return image
            start = vmlinuz.find(magic, start + 1)
    raise SetupError("extract vmlinux", "no xz or gzip payload holding an ELF kernel in vmlinuz")


def cpio_newc(entries: Iterable[tuple[str, int, bytes, tuple[int, int]]]) -> bytes:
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


def build_initramfs(busybox: bytes, init: bytes, modules: Sequence[tuple[str, bytes]]) -> bytes:
    """The gzipped initramfs: busybox, INIT as /init, MODULES ((file name, contents), in
    load order) and modules.list, the order /init loads them in."""
    directory, node = 0o040755, (0, 0)
    entries = [
        (name, directory, b"", node)
        for name in ("bin", "dev", "proc", "sys", "ctl", "lower", "rw", "root", "modules")
    ]
    entries += [
        ("dev/console", 0o020600, b"", (5, 1)),  # init's stdio before devtmpfs is mounted
        ("bin/busybox", 0o100755, busybox, node),
        ("init", 0o100755, init, node),
        ("modules.list", 0o100644, "".join(f"{name}\n" for name, _ in modules).encode(), node),
    ]
    entries += [(f"modules/{name}", 0o100644, data, node) for name, data in modules]
    return gzip.compress(cpio_newc(entries), mtime=0)  # mtime=0: the same input, same bytes


# --- setup (I/O) -----------------------------------------------------------------------


def run_step(step: str, argv: list[str], cwd: Path | None = None) -> str:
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
        why = step_failure(proc.stdout, proc.returncode)
        raise SetupError(step, f"`{shlex.join(argv)}` failed: {why}")
    return proc.stdout


@functools.cache
def apt_update() -> None:
    run_step("apt-get update", ["apt-get", "update"])


def apt_get(step: str, args: list[str], cwd: Path | None = None) -> str:
    """apt-get ARGS; if it fails, refresh the package lists once (missing or stale) and retry."""
    try:
        return run_step(step, ["apt-get", *args], cwd=cwd)
    except SetupError:
        apt_update()
        return run_step(step, ["apt-get", *args], cwd=cwd)


def ensure_host_tools() -> None:
    if shutil.which("qemu-system-x86_64") and shutil.which("candump"):
        return
    step = "install " + " ".join(HOST_PACKAGES)
    if os.geteuid() != 0:
        raise SetupError(
            step, "qemu-system-x86_64 or candump is missing and only root can apt-get install them"
        )
    log(f"installing {' '.join(HOST_PACKAGES)} (once)")
    apt_get(step, ["install", "-y", "--no-install-recommends", *HOST_PACKAGES])


def kernel_package() -> str:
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
        package = kernel_package_of(out)
        if package:
            return package
    raise SetupError(
        "resolve the kernel package",
        "apt-cache shows no linux-image-*-amd64 dependency of linux-image-amd64",
    )


def cached_deb(debs: Path, package: str) -> Path:
    """The cached .deb of PACKAGE, downloaded (not installed) if it is not there yet."""
    found = newest_deb(os.listdir(debs), re.escape(package))
    if not found:
        log(f"downloading {package} (once)")
        apt_get(f"download {package}", ["download", package], cwd=debs)
        found = newest_deb(os.listdir(debs), re.escape(package))
    if not found:
        raise SetupError(f"download {package}", f"apt-get left no {package}_*.deb in {debs}")
    return debs / found


def module_load_order(moddir: Path) -> list[Path]:
    """The .ko files of GUEST_MODULES and their dependencies, in load order. The package
    has no modules.dep (depmod runs at install time), so each module's depends= tag is
    read, of the modules needed only."""
    files = {module_name(ko.name): ko for ko in moddir.rglob("*.ko")}
    builtin_file = moddir / "modules.builtin"
    builtin = (
        {module_name(Path(line).name) for line in builtin_file.read_text().split()}
        if builtin_file.exists()
        else set()
    )

    def depends(name: str) -> list[str] | None:
        return modinfo_depends(files[name].read_bytes()) if name in files else None

    return [files[name] for name in load_order(GUEST_MODULES, depends, builtin)]


def guest_boot_files() -> tuple[Path, Path]:
    """(vmlinux, initramfs) from the cache, building them (and installing qemu) if needed.
    Cached as boot-<kernel version>-<boot_key>/."""
    ensure_host_tools()
    key = boot_key(INIT_SCRIPT.read_bytes())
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


def build_boot_dir(key: str) -> Path:
    debs = CACHE_DIR / "debs"
    debs.mkdir(exist_ok=True)
    found = newest_deb(os.listdir(debs), KERNEL_PACKAGE)
    kernel_deb = debs / found if found else cached_deb(debs, kernel_package())
    busybox_deb = cached_deb(debs, "busybox-static")
    log(f"building the guest kernel and initramfs from {kernel_deb.name} (once)")
    with tempfile.TemporaryDirectory(dir=CACHE_DIR, prefix="build-") as tmp_name:
        tmp = Path(tmp_name)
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
            build_initramfs(
                (tmp / "busybox" / "bin" / "busybox").read_bytes(),
                INIT_SCRIPT.read_bytes(),
                [(ko.name, ko.read_bytes()) for ko in modules],
            )
        )
        for stale in CACHE_DIR.glob("boot-*"):  # built from an older /init or module list
            shutil.rmtree(stale)
        boot = CACHE_DIR / f"boot-{version}-{key}"
        staging.rename(boot)  # atomic: a boot dir is either complete or absent
    return boot


# --- run (I/O) -------------------------------------------------------------------------


def native_vcan_ready() -> bool:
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


def run_native(command: list[str], timeout: float) -> int:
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


def shim_python_dir(env: Mapping[str, str]) -> str | None:
    """The directory of the interpreter behind the python3 that PATH finds, if that is a
    pyenv shim; None otherwise."""
    python = shutil.which("python3", path=env.get("PATH", os.defpath))
    if not python or Path(python).parent.name != "shims":
        return None
    real = subprocess.run(
        [python, "-c", "import sys; print(sys.executable)"],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    ).stdout.strip()
    return os.path.dirname(real) if real else None


def pump(
    qemu: subprocess.Popen[bytes],
    listeners: list[tuple[socket.socket, BinaryIO]],
    console: bytearray,
    verbose: bool,
    deadline: float,
) -> bool:
    """Forward the guest's stdout/stderr ports to ours and keep the serial console (kernel
    and /init messages) in CONSOLE. Returns False if the deadline passed first."""
    assert qemu.stdout is not None
    selector = selectors.DefaultSelector()
    selector.register(qemu.stdout, selectors.EVENT_READ, "console")
    for listener, sink in listeners:
        selector.register(listener, selectors.EVENT_READ, ("listen", listener, sink))
    while any(key.data[0] != "listen" for key in selector.get_map().values()):
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return False
        for key, _ in selector.select(remaining):
            if key.data[0] == "listen":  # qemu connects once to each port's socket
                selector.unregister(key.fileobj)
                connection, _ = key.data[1].accept()
                selector.register(connection, selectors.EVENT_READ, ("port", key.data[2]))
                continue
            data = os.read(key.fd, 65536)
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


def read_if_exists(path: Path) -> str | None:
    return path.read_text() if path.exists() else None


def run_guest(args: argparse.Namespace, share: str, why: str) -> int:
    vmlinux, initramfs = guest_boot_files()
    log(f"running the command in a QEMU guest ({why})")
    path = guest_path(
        os.environ.get("PATH", os.defpath),
        os.environ.get("VIRTUAL_ENV"),
        shim_python_dir(os.environ),
    )
    env = guest_env(os.environ, path)
    with tempfile.TemporaryDirectory(prefix="vcan-run-") as ctl_name:
        ctl = Path(ctl_name)
        (ctl / "cmd.sh").write_bytes(command_script(args.command, os.getcwd(), env))
        (ctl / "guest.conf").write_bytes(guest_conf(share, socket.gethostname()))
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
        status, failure = guest_status(
            read_if_exists(ctl / "exit-code"),
            read_if_exists(ctl / "guest-failure"),
            qemu.returncode,
        )
        if failure is not None:
            if not args.verbose:
                log("guest console (tail):")
                sys.stderr.buffer.write(bytes(console[-4000:]))
            log(f"guest failed: {failure}")
        return status


def main(argv: Sequence[str]) -> int:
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
