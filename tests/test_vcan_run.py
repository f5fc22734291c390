"""The pure parts of scripts/vcan_run.py (what scripts/vcan-run runs), without a guest.

No QEMU, network or root: the guest's cmd.sh and guest.conf are run by the host's /bin/sh
(POSIX, like the guest's busybox sh), the status mapping by short host processes.
"""

import gzip
import importlib.util
import json
import lzma
import os
import re
import shutil
import subprocess
import sys
import time
import zlib
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

SCRIPTS = Path(__file__).resolve().parent.parent / "scripts"
# scripts/ is not a package: load the module from its file, as the wrapper's sys.path does
_spec = importlib.util.spec_from_file_location("vcan_run", SCRIPTS / "vcan_run.py")
assert _spec and _spec.loader
vr = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(vr)

# A child that prints its arguments, cwd and environment as raw bytes (hex), so that the
# comparison does not depend on any encoding.
SHOW = (
    "import json, os, sys; print(json.dumps({'argv': [os.fsencode(a).hex() for a in sys.argv[1:]],"
    " 'cwd': os.fsencode(os.getcwd()).hex(),"
    " 'env': {k: os.fsencode(v).hex() for k, v in os.environ.items()}}))"
)
# Anything a command line can hold: every byte but NUL, decoded as Python decodes argv.
ARG = st.binary(max_size=12).filter(lambda b: b"\0" not in b).map(os.fsdecode)
ENV_NAME = st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,8}", fullmatch=True).filter(
    lambda name: name not in {"PWD", "SHLVL", "_", "OLDPWD"}  # the shell sets these itself
)


def run_script(script: bytes, tmp_path: Path) -> subprocess.CompletedProcess[bytes]:
    """Run a generated cmd.sh as the guest does, with an empty environment."""
    path = tmp_path / "cmd.sh"
    path.write_bytes(script)
    return subprocess.run(["env", "-i", "/bin/sh", str(path)], capture_output=True, timeout=30)


# --- command line ----------------------------------------------------------------------


def test_everything_after_the_first_double_dash_is_the_command_verbatim():
    args = vr.parse_args(["--timeout", "5", "--", "cmd", "--timeout", "9", "-v", "--", "x"])
    assert args.command == ["cmd", "--timeout", "9", "-v", "--", "x"]
    assert args.timeout == 5
    assert not args.verbose


def test_defaults():
    args = vr.parse_args(["--", "true"])
    assert (args.share, args.timeout, args.cpus) == (Path(".vcan-out"), 1200, 1)
    assert not (args.guest or args.native_only or args.setup_only or args.verbose)


def test_setup_only_needs_no_command():
    assert vr.parse_args(["--setup-only"]).command == []


@pytest.mark.parametrize(
    "argv",
    [
        [],  # no command
        ["--"],  # still no command
        ["true"],  # the command must follow --
        ["--guest", "--native-only", "--", "true"],
        ["--timeout", "soon", "--", "true"],
        ["--cpus", "1.5", "--", "true"],
        ["--no-such-option", "--", "true"],
    ],
)
def test_bad_usage_exits_2(argv, capsys):
    with pytest.raises(SystemExit) as exit_:
        vr.parse_args(argv)
    assert exit_.value.code == 2
    assert "usage: vcan-run" in capsys.readouterr().err


def test_the_wrapper_runs_the_module_from_any_directory(tmp_path):
    wrapper = SCRIPTS / "vcan-run"
    usage = subprocess.run([wrapper], cwd=tmp_path, capture_output=True, text=True)
    assert usage.returncode == 2
    assert "no command given after --" in usage.stderr
    help_ = subprocess.run([wrapper, "--help"], cwd=tmp_path, capture_output=True, text=True)
    assert help_.returncode == 0
    assert "125  the guest failed" in help_.stdout


# --- exit statuses ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("returncode", "status"), [(0, 0), (1, 1), (255, 255), (-9, 137), (-15, 143)]
)
def test_shell_status(returncode, status):
    assert vr.shell_status(returncode) == status


@pytest.mark.parametrize(
    ("command", "status"),
    [
        (["sh", "-c", "exit 7"], 7),
        (["sh", "-c", "kill -KILL $$"], 137),
        (["sh", "-c", "kill -TERM $$"], 143),
        (["/nonexistent/command"], 127),
    ],
)
def test_run_native_statuses(command, status):
    assert vr.run_native(command, timeout=30) == status


def test_run_native_not_executable_is_126(tmp_path):
    script = tmp_path / "script"
    script.write_text("#!/bin/sh\n")
    assert vr.run_native([str(script)], timeout=30) == 126


def test_run_native_kills_at_the_timeout(capsys):
    start = time.monotonic()
    assert vr.run_native(["sleep", "30"], timeout=0.3) == vr.EXIT_TIMEOUT
    assert time.monotonic() - start < 10
    assert "timed out after 0.3 s" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("exit_code", "failure", "expected"),
    [
        ("0\n", None, (0, None)),
        ("3\n", None, (3, None)),
        ("137\n", "ignored", (137, None)),  # the command ran: its status wins
        (None, "insmod vcan.ko failed\n", (125, "insmod vcan.ko failed")),
        ("", "cannot mount the host root", (125, "cannot mount the host root")),
        ("1x\n", "cut short", (125, "cut short")),  # a torn write is not a status
    ],
)
def test_guest_status(exit_code, failure, expected):
    assert vr.guest_status(exit_code, failure, qemu_status=0) == expected


def test_guest_status_without_any_file_names_qemu_status():
    status, why = vr.guest_status(None, None, qemu_status=-6)
    assert status == vr.EXIT_GUEST_FAILED
    assert why is not None and "qemu exit status -6" in why


@pytest.mark.parametrize(
    ("output", "line"),
    [
        ("Reading...\nE: Unable to locate package x\nE: second\nDone\n", "E: second"),
        ("one\ntwo\n\n  \n", "two"),
        ("", "exit status 100"),
    ],
)
def test_step_failure_picks_the_most_telling_line(output, line):
    assert vr.step_failure(output, 100) == line


# --- what the guest runs ---------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    command=st.lists(ARG, max_size=5),
    env=st.dictionaries(ENV_NAME, ARG, max_size=4),
)
def test_command_and_environment_arrive_unchanged(tmp_path_factory, command, env):
    tmp_path = tmp_path_factory.mktemp("cmd")
    env = {**env, "PATH": os.defpath}
    script = vr.command_script([sys.executable, "-S", "-c", SHOW, *command], str(tmp_path), env)
    proc = run_script(script, tmp_path)
    assert proc.returncode == 0, proc.stderr
    seen = json.loads(proc.stdout)
    assert seen["argv"] == [os.fsencode(arg).hex() for arg in command]
    assert bytes.fromhex(seen["cwd"]) == os.fsencode(tmp_path)
    for name, value in env.items():
        assert seen["env"].get(name) == os.fsencode(value).hex(), name


def test_cwd_with_shell_characters_and_names_a_shell_cannot_export(tmp_path):
    cwd = tmp_path / 'it\'s a $dir\n`x` \\ "y"'
    cwd.mkdir()
    env = {"PATH": os.defpath, "OK": "1", "NOT-A-NAME": "x", "1BAD": "y", "": "z"}
    proc = run_script(
        vr.command_script([sys.executable, "-S", "-c", SHOW], str(cwd), env), tmp_path
    )
    assert proc.returncode == 0, proc.stderr
    seen = json.loads(proc.stdout)
    assert bytes.fromhex(seen["cwd"]) == os.fsencode(cwd)
    assert seen["env"]["OK"] == b"1".hex()
    assert not {"NOT-A-NAME", "1BAD", ""} & set(seen["env"])


def test_a_missing_cwd_is_a_guest_failure(tmp_path):
    script = vr.command_script(["true"], str(tmp_path / "gone"), {"PATH": os.defpath})
    proc = run_script(script, tmp_path)
    assert proc.returncode == vr.EXIT_GUEST_FAILED
    assert b"vcan-run: cannot enter" in proc.stderr


@settings(max_examples=40, deadline=None)
@given(share=ARG.filter(bool), host_name=ARG)
def test_guest_conf_sources_back_to_the_same_values(tmp_path_factory, share, host_name):
    tmp_path = tmp_path_factory.mktemp("conf")
    (tmp_path / "guest.conf").write_bytes(vr.guest_conf(share, host_name))
    proc = subprocess.run(
        ["/bin/sh", "-c", '. ./guest.conf && printf "%s\\0%s" "$SHARE" "$HOST_NAME"'],
        cwd=tmp_path,
        capture_output=True,
        timeout=30,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split(b"\0") == [os.fsencode(share), os.fsencode(host_name)]


def test_guest_path_puts_the_venv_and_the_real_python_first_once():
    path = os.pathsep.join(["/root/.pyenv/shims", "/venv/bin", "/usr/bin", "/usr/bin"])
    got = vr.guest_path(path, "/venv", "/root/.pyenv/versions/3.11.7/bin")
    assert got.split(os.pathsep) == [
        "/venv/bin",
        "/root/.pyenv/versions/3.11.7/bin",
        "/root/.pyenv/shims",
        "/usr/bin",
    ]
    assert vr.guest_path("/usr/bin:/bin", None, None) == "/usr/bin:/bin"


def test_guest_env_drops_the_host_session_and_marks_the_guest():
    environ = {"HOME": "/root", "DISPLAY": ":0", "SSH_AUTH_SOCK": "/s", "PATH": "/bin", "X": ""}
    assert vr.guest_env(environ, "/venv/bin:/bin") == {
        "HOME": "/root",
        "X": "",
        "PATH": "/venv/bin:/bin",
        "VCAN_RUN_GUEST": "1",
    }


def test_qemu_argv_escapes_commas_and_names_the_ports_as_init_expects():
    ctl, share = Path("/tmp/a,b"), "/work/x,,y"
    sockets = {"stdout": ctl / "out,sock", "stderr": ctl / "err.sock"}
    argv = vr.qemu_argv(Path("/c/vmlinux"), Path("/c/initramfs.gz"), 3, ctl, share, sockets)
    assert argv[argv.index("-smp") + 1] == "3"
    assert argv[argv.index("-kernel") + 1] == "/c/vmlinux"
    options = [argv[i + 1] for i, word in enumerate(argv) if word in ("-virtfs", "-chardev")]

    def fields(option):  # qemu's own reading: a single comma separates, ",," is a comma
        return dict(
            field.replace(",,", ",").split("=", 1)
            for field in re.split(r"(?<!,),(?!,)", option)
            if "=" in field
        )

    paths = {fields(option).get("mount_tag") or fields(option)["id"]: fields(option)["path"]
             for option in options}  # fmt: skip
    assert paths == {
        "hostroot": "/",
        "vcanctl": str(ctl),
        "vcanshare": share,
        "stdout": str(sockets["stdout"]),
        "stderr": str(sockets["stderr"]),
    }
    ports = [argv[i + 1] for i, word in enumerate(argv) if word == "-device"][1:]
    assert [fields(port)["name"] for port in ports] == ["vcan.stdout", "vcan.stderr"]
    assert [fields(port)["nr"] for port in ports] == ["1", "2"]
    # the other side of the contract: /init mounts these tags and looks for these ports
    init = vr.INIT_SCRIPT.read_text()
    for word in ["hostroot", "vcanctl", "vcanshare", "vcan.stdout", "vcan.stderr"]:
        assert re.search(rf"(?<![\w.]){re.escape(word)}(?![\w.])", init), word


# --- which .deb ------------------------------------------------------------------------


def test_parse_deb_name():
    assert vr.parse_deb_name("busybox-static_1%3a1.35.0-4+deb12u1+b1_amd64.deb") == vr.Deb(
        "busybox-static", "1:1.35.0-4+deb12u1+b1", "amd64"
    )
    assert vr.parse_deb_name("busybox-static_1.35.0.deb") is None
    assert vr.parse_deb_name("notes.txt") is None


def test_newest_kernel_deb_by_version_not_by_name():
    names = [
        "linux-image-6.1.0-9-amd64_6.1.27-1_amd64.deb",
        "linux-image-6.1.0-10-amd64_6.1.38-2_amd64.deb",  # sorts first as a string
        "linux-image-amd64_6.1.99-1_amd64.deb",  # the metapackage: no kernel in it
        "busybox-static_1%3a1.35.0-4_amd64.deb",
        ".lock",
    ]
    assert vr.newest_deb(names, vr.KERNEL_PACKAGE) == names[1]
    assert vr.newest_deb(names, "linux-image-6[.]1[.]0-9-amd64") == names[0]


def test_newest_deb_honours_the_epoch_and_the_exact_package():
    names = ["busybox-static_1%3a1.30-1_amd64.deb", "busybox-static_1.36-1_amd64.deb"]
    assert vr.newest_deb(names, "busybox-static") == names[0]
    assert vr.newest_deb(names, "busybox") is None
    assert vr.newest_deb([], "busybox-static") is None


@pytest.mark.parametrize(
    ("older", "newer"),
    [
        ("1.0~rc1", "1.0"),
        ("1.0", "1.0a"),
        ("1.0", "1.0+b1"),
        ("1.0-1", "1.0-2"),
        ("1.0-9", "1.0-10"),
        ("6.1.99-1", "6.1.119-1"),
        ("2.0", "1:0.1"),
        ("1.0~~", "1.0~"),
        ("1.0-1~bpo1", "1.0-1"),
        ("1:1.0:2", "1:1.0:10"),  # after the epoch, the upstream part may hold ':'
    ],
)
def test_compare_versions_orders(older, newer):
    assert vr.compare_versions(older, newer) < 0
    assert vr.compare_versions(newer, older) > 0


@pytest.mark.parametrize(("a", "b"), [("1.01", "1.1"), ("0:1.0", "1.0"), ("1.0-0", "1.0-00")])
def test_compare_versions_equal(a, b):
    assert vr.compare_versions(a, b) == 0


VERSION = st.builds(
    lambda epoch, upstream, revision: f"{epoch}{upstream}{revision}",
    st.sampled_from(["", "0:", "1:", "2:"]),
    st.from_regex(r"[0-9][0-9a-cA.+~]{0,6}", fullmatch=True),
    st.sampled_from([""]) | st.from_regex(r"-[0-9a-c.+~]{1,4}", fullmatch=True),
)


@pytest.mark.skipif(shutil.which("dpkg") is None, reason="dpkg is the reference")
@settings(max_examples=150, deadline=None)
@given(a=VERSION, b=VERSION)
def test_compare_versions_agrees_with_dpkg(a, b):
    def dpkg(relation):
        return subprocess.run(["dpkg", "--compare-versions", a, relation, b]).returncode == 0

    ours = vr.compare_versions(a, b)
    assert (ours < 0, ours == 0) == (dpkg("lt"), dpkg("eq")), (a, b)


def test_kernel_package_of_apt_cache_depends():
    out = (
        "linux-image-amd64\n"
        "  Depends: linux-image-6.1.0-50-amd64\n"
        "  Recommends: firmware-linux-free\n"
    )
    assert vr.kernel_package_of(out) == "linux-image-6.1.0-50-amd64"
    assert vr.kernel_package_of("linux-image-amd64\n  Depends: initramfs-tools\n") is None
    assert vr.kernel_package_of("") is None


# --- boot files ------------------------------------------------------------------------


def test_cache_dir(tmp_path):
    assert vr.cache_dir({"XDG_CACHE_HOME": "/x"}, tmp_path) == Path("/x/rigctl/vcan-guest")
    expected = tmp_path / ".cache" / "rigctl" / "vcan-guest"
    assert vr.cache_dir({"XDG_CACHE_HOME": ""}, tmp_path) == expected
    assert vr.cache_dir({}, tmp_path) == expected


def test_boot_key_follows_init():
    init = vr.INIT_SCRIPT.read_bytes()
    key = vr.boot_key(init)
    assert re.fullmatch(r"[0-9a-f]{12}", key)
    assert vr.boot_key(init) == key
    assert vr.boot_key(init + b"\n# edited\n") != key


def test_modinfo_depends():
    ko = b"\x7fELF...\0license=GPL\0depends=can-dev,can\0intree=Y\0"
    assert vr.modinfo_depends(ko) == ["can_dev", "can"]
    assert vr.modinfo_depends(b"\0depends=\0vermagic=6.1\0") == []
    assert vr.modinfo_depends(b"no modinfo here") == []


def test_load_order_skips_builtins_and_names_a_missing_module():
    depends = {"vcan": ["can_dev"], "can_dev": ["can"], "can": [], "9p": ["netfs"]}
    assert vr.load_order(["vcan"], depends.get, set()) == ["can", "can_dev", "vcan"]
    assert vr.load_order(["vcan"], depends.get, {"can_dev"}) == ["vcan"]
    with pytest.raises(vr.SetupError, match=r"netfs\.ko is not in the kernel package"):
        vr.load_order(["9p"], depends.get, set())


@given(
    st.integers(1, 12).flatmap(
        lambda n: st.tuples(
            st.tuples(*[st.sets(st.integers(0, i - 1)) if i else st.just(set()) for i in range(n)]),
            st.sets(st.integers(0, n - 1)),
            st.sets(st.integers(0, n - 1)),
        )
    )
)
def test_load_order_is_a_topological_order_of_what_is_needed(case):
    deps, wanted, builtin = case  # module i depends on modules < i: a random DAG
    depends = {f"m{i}": [f"m{d}" for d in sorted(ds)] for i, ds in enumerate(deps)}
    order = vr.load_order(
        [f"m{i}" for i in sorted(wanted)], depends.get, {f"m{i}" for i in builtin}
    )
    assert len(order) == len(set(order))
    assert not set(order) & {f"m{i}" for i in builtin}
    for position, name in enumerate(order):
        assert {dep for dep in depends[name] if dep in order} <= set(order[:position])
    needed, todo = set(), [f"m{i}" for i in wanted if i not in builtin]
    while todo:  # what wanted reaches without going through a builtin
        name = todo.pop()
        if name not in needed:
            needed.add(name)
            todo += [dep for dep in depends[name] if int(dep[1:]) not in builtin]
    assert set(order) == needed


ELF = b"\x7fELF" + bytes(range(256)) * 8


@pytest.mark.parametrize(
    "payload",
    [
        lzma.compress(ELF, format=lzma.FORMAT_XZ),
        gzip.compress(ELF),
    ],
)
def test_extract_vmlinux_finds_the_payload_after_decoys(payload):
    decoys = b"\xfd7zXZ\x00not xz" + b"\x1f\x8b\x08not gzip" + zlib.compress(b"x")
    assert vr.extract_vmlinux(b"MZ setup stub" + decoys + payload + b"\0" * 64) == ELF


def test_extract_vmlinux_without_an_elf_payload():
    not_a_kernel = b"stub" + lzma.compress(b"just data", format=lzma.FORMAT_XZ)
    with pytest.raises(vr.SetupError, match="extract vmlinux"):
        vr.extract_vmlinux(not_a_kernel)


def read_newc(archive: bytes) -> list[tuple[str, int, bytes, tuple[int, int]]]:
    """An independent reader of the cpio 'newc' format (the kernel's initramfs format)."""
    entries, offset = [], 0
    while True:
        assert archive[offset : offset + 6] == b"070701"
        fields = [int(archive[offset + 6 + 8 * i : offset + 14 + 8 * i], 16) for i in range(13)]
        size, name_size = fields[6], fields[11]
        name_start = offset + 110
        name = archive[name_start : name_start + name_size - 1].decode()
        data_start = (name_start + name_size + 3) & ~3
        data = archive[data_start : data_start + size]
        offset = (data_start + size + 3) & ~3
        if name == "TRAILER!!!":
            assert offset == len(archive)
            return entries
        entries.append((name, fields[1], data, (fields[9], fields[10])))


def test_initramfs_holds_busybox_init_and_the_modules_in_load_order():
    modules = [("can.ko", b"C" * 5), ("can-dev.ko", b"D" * 3), ("vcan.ko", b"V")]
    image = vr.build_initramfs(b"busybox!", b"#!/bin/busybox sh\n", modules)
    assert vr.build_initramfs(b"busybox!", b"#!/bin/busybox sh\n", modules) == image
    files = {name: (mode, data, dev) for name, mode, data, dev in read_newc(gzip.decompress(image))}
    assert files["init"] == (0o100755, b"#!/bin/busybox sh\n", (0, 0))
    assert files["bin/busybox"] == (0o100755, b"busybox!", (0, 0))
    assert files["dev/console"] == (0o020600, b"", (5, 1))
    assert files["modules.list"][1] == b"can.ko\ncan-dev.ko\nvcan.ko\n"
    for name, data in modules:
        assert files[f"modules/{name}"] == (0o100644, data, (0, 0))
    for folder in ("bin", "dev", "proc", "sys", "ctl", "lower", "rw", "root", "modules"):
        assert files[folder][0] == 0o040755
