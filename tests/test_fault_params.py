"""Fault parameters are checked when a fault is parsed (--fault or [[fault]]), so a fault
never fails when it fires; every burst of frames it sends is bounded and ends on the
rig's stop request. In process, on python-can's virtual bus: no real time involved."""

import itertools
import math
import signal
import subprocess
import sys

import can
import pytest

from drivers.profile import default_role_codec
from rigctl.params import (
    FAULT_PARAMS,
    FAULT_TARGETS,
    FAULTS,
    Fault,
    load_scenario,
    out_of_range_values,
)
from virtual_rig.cli import LinkError, _ip_link
from virtual_rig.faults import FaultInjector, parse_fault

from .test_params import edit, only, refusal

pytestmark = pytest.mark.realtime

_channels = itertools.count()


def refused_spec(text: str) -> str:
    with pytest.raises(ValueError) as info:
        parse_fault(text)
    return str(info.value)


def test_fault_babble_1e9_is_refused_with_its_range():
    assert refused_spec("babble:DP_SENSOR@1+1=1e9") == (
        "--fault 'babble:DP_SENSOR@1+1=1e9': param: babble takes a number in [0.1, 10] "
        "frames/ms, got 1000000000.0"
    )


def test_fault_delay_minus_500_is_refused():
    assert "param: delay takes a number in (0, 10000] ms, got -500.0" in refused_spec(
        "delay:DP_SENSOR@1+1=-500"
    )


@pytest.mark.parametrize(
    ("spec", "key"),
    [
        ("drop:DP_SENSOR@nan+1", "start_s"),
        ("drop:DP_SENSOR@inf+1", "start_s"),
        ("drop:DP_SENSOR@1+nan", "duration_s"),
        ("drop:DP_SENSOR@1+0", "duration_s"),
        ("drop:DP_SENSOR@1+1=3", "param"),
        ("drop:NO_SUCH@1+1", "target"),
        ("drop@1+1", "target"),
        ("bus_loss@1+1000", "duration_s"),
        ("delay:DP_SENSOR@1+1=abc", "param"),
        ("out_of_range:DP_SENSOR@1+1=1e5", "param"),  # inside the DBC range: no fault
        ("out_of_range:DP_SENSOR@1+1=1e9", "param"),  # more than the signal's bits hold
        ("jam:DP_SENSOR@1+1", "name"),
    ],
)
def test_bad_fault_spec_names_the_field(spec, key):
    message = refused_spec(spec)
    assert message.startswith(f"--fault '{spec}': {key}: "), message


@pytest.mark.parametrize(
    ("table", "key", "text"),
    [
        ('param = "abc"', "param", "delay takes a number in (0, 10000] ms, got 'abc'"),
        ("param = -500", "param", "delay takes a number in (0, 10000] ms, got -500"),
        ("param = true", "param", "delay takes a number in (0, 10000] ms, got True"),
        ("start_s = nan", "start_s", "expected a number of seconds in [0, ∞), got nan"),
        ("start_s = 80.0", "start_s", "80 s is not before the scenario's end at 80 s: the fault would never act"),
        ("duration_s = inf", "duration_s", "expected a number of seconds in (0, ∞), got inf"),
        ('target = ["DP_SENSOR"]', "target", "expected a frame name"),
        ("when = 3", "when", "unknown key"),
    ],
)  # fmt: skip
def test_bad_fault_table_is_refused_at_load(tmp_configs, table, key, text):
    """[[fault]] param = "abc" crashed the rig when it fired; start_s = nan never fired."""
    path = tmp_configs / "scenarios" / "paper.toml"
    fields = {"name": '"delay"', "target": '"DP_SENSOR"', "start_s": "4.0", "duration_s": "1.0"}
    k, _, v = table.partition(" = ")
    fields[k] = v
    edit(path, "[reference.alpha_m]", "[[fault]]\n" + "".join(f"{a} = {b}\n" for a, b in fields.items())
         + "[reference.alpha_m]")  # fmt: skip
    assert only(refusal(path)).startswith(f"{path}:fault[0].{key}: {text}")


def test_fault_table_without_a_name_is_refused(tmp_configs):
    path = tmp_configs / "scenarios" / "paper.toml"
    edit(
        path,
        "[reference.alpha_m]",
        "[[fault]]\nstart_s = 1.0\nduration_s = 1.0\n[reference.alpha_m]",
    )
    assert only(refusal(path)) == f"{path}:fault[0].name: missing"


def valid_params(name, target):
    """Every fault's parameter at the ends of its range (and its default, None)."""
    if name in FAULT_PARAMS:
        spec = FAULT_PARAMS[name]
        lo = math.nextafter(spec.lo, math.inf) if spec.open_lo else spec.lo
        return [None, lo, spec.hi]
    if name == "out_of_range":
        (lo, hi), (held_lo, held_hi), _ = out_of_range_values(target)
        ends = [held_hi, math.nextafter(hi, math.inf)]
        return [None, *ends, *([held_lo, math.nextafter(lo, -math.inf)] if held_lo < lo else [])]
    return [None]


def every_valid_fault():
    for name in FAULTS:
        for target in ("",) if name == "bus_loss" else FAULT_TARGETS:
            for param in valid_params(name, target):
                yield Fault(name, target, 0.0, 1.0, param)


class CountingBus:
    """A python-can virtual bus that counts what it sends (and may ask to stop)."""

    def __init__(self):
        channel = f"fault-params-{next(_channels)}"
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.spy = can.Bus(interface="virtual", channel=channel)
        self.sent = 0

    def send(self, msg):
        self.bus.send(msg)
        self.sent += 1

    def received(self):
        n = 0
        while self.spy.recv(timeout=0) is not None:
            n += 1
        return n

    def shutdown(self):
        self.bus.shutdown()
        self.spy.shutdown()


@pytest.mark.parametrize(
    "fault", list(every_valid_fault()), ids=lambda f: f"{f.name}-{f.target}-{f.param}"
)
def test_every_valid_fault_fires_without_error(fault):
    """Sweep over every fault, target and the ends of its parameter's range: the fault
    acts (it is counted) and its frames reach the bus; a burst is at most 100 frames."""
    bus = CountingBus()
    links = []
    injector = FaultInjector(bus, default_role_codec(), (fault,), set_link=links.append)
    for step in range(3):
        now = 0.01 * step
        for name in FAULT_TARGETS:
            injector.send_sample(name, 1.0, now)
        before = bus.sent
        injector.tick(now)
        assert bus.sent - before <= 100
    injector.close()
    assert injector.injected[fault.name] >= 1
    assert bus.received() == bus.sent
    if fault.name == "bus_loss":
        assert links == [False, True]
    bus.shutdown()


def test_babble_sends_its_rate_and_ends_on_the_stop_request():
    bus = CountingBus()
    stop_after = 7
    injector = FaultInjector(bus, default_role_codec(), (parse_fault("babble:DP_SENSOR@0+1=10"),),
                             stop=lambda: bus.sent >= stop_after)  # fmt: skip
    injector.tick(0.0)
    assert bus.received() == stop_after  # not the 100 frames of a full 10 ms step
    free = FaultInjector(bus, default_role_codec(), (parse_fault("babble:DP_SENSOR@0+1=10"),))
    free.tick(0.0)
    assert bus.received() == 100
    bus.shutdown()


def test_delayed_frames_stop_being_released_on_the_stop_request():
    bus = CountingBus()
    stopping = []
    injector = FaultInjector(bus, default_role_codec(), (parse_fault("delay:DP_SENSOR@0+1=1"),),
                             stop=lambda: bool(stopping))  # fmt: skip
    for step in range(5):
        injector.send_sample("DP_SENSOR", 1e5, 0.001 * step)
    assert bus.sent == 0
    stopping.append(True)
    injector.tick(1.0)
    assert bus.sent == 0
    stopping.clear()
    injector.tick(1.0)
    assert bus.received() == 5
    bus.shutdown()


def test_shipped_scenarios_carry_no_fault_that_cannot_fire(paper):
    assert paper.faults == ()
    sc = load_scenario(paper.source)
    assert all(f.start_s < sc.duration_s for f in sc.faults)


def test_virtual_rig_babbling_at_its_highest_rate_still_stops_on_sigterm(tmp_configs):
    """babble=1e9 flooded ~1 M frames and ignored SIGTERM. At the highest allowed rate the
    rig process, told to stop while babbling, ends by itself with exit 0 and its summary."""
    path = tmp_configs / "scenarios" / "paper_30s.toml"
    argv = [sys.executable, "-m", "virtual_rig.cli", "--scenario", str(path), "--bus",
            "virtual:babble", "--fault", "babble:DP_SENSOR@0+60=10"]  # fmt: skip
    with subprocess.Popen(argv, stderr=subprocess.PIPE, text=True) as proc:
        assert proc.stderr is not None
        for line in proc.stderr:  # until the fault acts (EOF if the rig died)
            if "fault babble active" in line:
                break
        proc.send_signal(signal.SIGTERM)
        _, rest = proc.communicate(timeout=60)
    assert proc.returncode == 0, rest
    assert "faults injected (frames or steps): {'babble':" in rest


def test_a_link_that_cannot_be_set_is_a_link_error_not_a_hang_or_a_traceback():
    """bus_loss runs `ip link`: bounded by a timeout, and its failure is one error line
    (the rig then exits 3) rather than an exception from inside the rig's loop."""
    with pytest.raises(LinkError, match=r"^fault bus_loss: ip link set rigctl-none0 down: "):
        _ip_link("rigctl-none0", False)
