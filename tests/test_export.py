"""`rigctl export`: a recording's frames in the field's log formats, read back by python-can;
a format it cannot write is refused before anything is written."""

import dataclasses
import importlib.util

import can
import pytest

from rigctl.cli import main
from rigctl.export import export_frames
from rigctl.recording.reader import read_recording

from .test_replay import record


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path, _ = record(tmp_path_factory.mktemp("export"), lockstep=True, duration_s=2.0)
    return path, read_recording(path)


def frames_of(rec):
    return [(f.message.arbitration_id, bytes(f.message.data)) for f in rec.frames]


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf", ".trc", ".csv"])
def test_every_frame_reads_back_in_order(recording, tmp_path, suffix, capsys):
    path, rec = recording
    out = tmp_path / f"frames{suffix}"
    assert main(["export", str(path), "--to", str(out)]) == 0
    assert f"wrote {len(rec.frames)} frames to {out}" in capsys.readouterr().out
    back = list(can.LogReader(out))
    assert [(m.arbitration_id, bytes(m.data)) for m in back] == frames_of(rec)
    if suffix in (".log", ".asc", ".blf"):  # the formats that carry the direction
        assert [m.is_rx for m in back] == [f.direction == "rx" for f in rec.frames]
    stamps = [m.timestamp for m in back]
    assert stamps == sorted(stamps)


def test_mdf4_is_written_with_asammdf_or_refused_naming_the_extra(recording, tmp_path, capsys):
    path, rec = recording
    out = tmp_path / "frames.mf4"
    code = main(["export", str(path), "--to", str(out)])
    if importlib.util.find_spec("asammdf") is None:
        assert code == 2 and not out.exists()
        assert "--to " + str(out) + ": MDF4 needs asammdf: pip install 'rigctl[mf4]'" in (
            capsys.readouterr().err
        )
    else:
        assert code == 0
        assert [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(out)] == frames_of(rec)


@pytest.mark.parametrize("command", [["export", "--to"], ["replay", "--export"]])
def test_an_unknown_format_is_refused_before_anything_is_written(recording, tmp_path, capsys,
                                                                 command):  # fmt: skip
    path, _ = recording
    out = tmp_path / "frames.xyz"
    assert main([command[0], str(path), command[1], str(out)]) == 2
    assert f"{command[1]} {out}: the format is chosen by the suffix: one of .log, .asc" in (
        capsys.readouterr().err
    )
    assert not out.exists()


def test_a_file_that_is_no_recording_is_one_line_and_exit_2(tmp_path, capsys):
    (tmp_path / "not.mcap").write_text("hello")
    assert main(["export", str(tmp_path / "not.mcap"), "--to", str(tmp_path / "f.log")]) == 2
    assert capsys.readouterr().err == f"rigctl export: {tmp_path / 'not.mcap'}: not an MCAP file\n"


@pytest.mark.parametrize(
    ("bus", "channel"),
    [("socketcan:vcan0", "vcan0"), ("pcan:PCAN_USBBUS1,bitrate=500000", "PCAN_USBBUS1"),
     ("udp_multicast:239.74.163.2", "239.74.163.2"), (None, "sim")],
)  # fmt: skip
def test_frames_are_exported_on_the_recorded_channel(recording, tmp_path, bus, channel):
    """Was always "vcan0"."""
    _, rec = recording
    run = dict(rec.metadata["rigctl.run"])
    run.pop("bus", None)
    if bus:
        run["bus"] = bus
    rec = dataclasses.replace(rec, metadata={**rec.metadata, "rigctl.run": run})
    out = tmp_path / "frames.log"
    assert export_frames(rec, out) == len(rec.frames)
    assert {m.channel for m in can.LogReader(out)} == {channel}
