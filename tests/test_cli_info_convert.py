"""``emacap info`` and ``emacap convert`` through the real entry point."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from emacap.cli.info import sensor_stats
from emacap.cli.main import main
from emacap.formats import read_recording, write_recording
from emacap.formats.amp import write_amp
from emacap.formats.pos import read_pos, write_pos
from emacap.formats.wav import write_wav
from emacap.model import SensorLayout
from emacap.recording_info import MetadataLossWarning

DATA = Path(__file__).parent / "data"
AG501 = DATA / "ag50x" / "artk_ag501.pos"
MAT = DATA / "mview" / "F01_B01_S01_R01_N.mat"


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_sensor_stats_against_numpy() -> None:
    rng = np.random.default_rng(5)
    pos = rng.normal(10, 3, (1000, 2, 3)).astype(np.float32)
    pos[100:150, 1] = np.nan
    rms = rng.uniform(0, 5, (1000, 2)).astype(np.float32)
    from emacap.cli import info

    info_block = info.BLOCK_FRAMES
    try:
        info.BLOCK_FRAMES = 64  # several blocks: the speed must be right across boundaries
        s = sensor_stats(pos, rms, 250.0)
    finally:
        info.BLOCK_FRAMES = info_block
    ok = pos[:, 1][np.isfinite(pos[:, 1]).all(axis=1)].astype(np.float64)
    np.testing.assert_allclose(s[1]["mean_mm"], ok.mean(axis=0), rtol=1e-9)
    np.testing.assert_allclose(s[1]["std_mm"], ok.std(axis=0), rtol=1e-6)
    np.testing.assert_allclose(s[1]["min_mm"], ok.min(axis=0))
    assert s[1]["nan_percent"] == pytest.approx(5.0) and s[0]["nan_percent"] == 0.0
    p0 = pos[:, 0].astype(np.float64)
    speed = np.linalg.norm(p0[5:] - p0[:-5], axis=1) * 250 / 5  # 250 Hz: 20 ms difference
    assert s[0]["peak_speed_mm_s"] == pytest.approx(speed.max())
    assert s[0]["rms_max"] == pytest.approx(float(rms[:, 0].max()))


def test_info_pos_text_and_json(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = _run(capsys, "info", str(AG501), "--layout", "medina2022")
    assert code == 0 and err == ""
    assert "V002" in out and "SamplingFrequencyHz=250" in out and "0.040 s" in out
    assert "TT" in out and "reference" in out  # names and roles from the layout
    code, out, _ = _run(capsys, "info", "--json", str(AG501))
    rep = json.loads(out)
    assert rep["n_channels"] == 16 and rep["n_samples"] == 10 and rep["header_size"] == 70
    ch1 = rep["channels"][0]
    assert ch1["min_mm"] == [1.0, 2.0, 3.0] and ch1["max_mm"] == [1009.0, 1010.0, 1011.0]
    assert ch1["rms_max"] == 1014.0 and ch1["nan_percent"] == 0.0


def test_info_mview_and_wav_and_amp(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(capsys, "info", "--json", str(MAT))
    rep = json.loads(out)
    assert code == 0 and rep["rate_hz"] == 100.0 and rep["audio"]["rate_hz"] == 44100.0
    assert [c["name"] for c in rep["channels"]][:3] == ["TR", "TB", "TT"]
    assert 50 < rep["channels"][2]["peak_speed_mm_s"] < 1000  # tongue tip, real speech
    write_wav(tmp_path / "a.wav", np.full((480, 2), 0.5, np.float32), 48000)
    code, out, _ = _run(capsys, "info", str(tmp_path / "a.wav"))
    assert code == 0 and "2 ch at 48000 Hz" in out and "-6.0" in out  # 0.5 full scale
    write_amp(tmp_path / "a.amp", np.ones((5, 2, 9)), 250, np.full((2, 9), 1.5))
    code, out, _ = _run(capsys, "info", "--json", str(tmp_path / "a.amp"))
    rep = json.loads(out)
    assert rep["format"] == "amp" and rep["channels"][1]["calibration"] == [1.5] * 9


def test_info_session_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], medina_layout: SensorLayout
) -> None:
    data = np.ones((50, 16, 7), np.float32)  # all zeros would be unplugged channels
    data[:, 13:, :3] = np.nan  # Ch14-16 are unused in medina2022: not dropout
    data[:10, 0, :3] = np.nan  # TD lost for 20 % of the trial
    for i in (1, 2):
        write_pos(tmp_path / f"{i:04d}.pos", data, 250)
    write_wav(tmp_path / "0001.wav", np.zeros((9600, 2)), 48000)
    medina_layout.save(tmp_path / "layout.toml")
    code, out, _ = _run(capsys, "info", str(tmp_path))
    assert code == 0 and "2 trials" in out and "0002" in out
    code, out, _ = _run(capsys, "info", "--json", str(tmp_path))
    rep = json.loads(out)
    assert [t["audio_duration_s"] for t in rep["trials"]] == [0.2, None]
    assert rep["trials"][0]["layout"] == "medina2022"
    assert rep["trials"][0]["nan_percent"] == pytest.approx(20 / 13)  # one of 13 sensors in use


def test_info_session_lists_every_trial_and_fails_for_an_unreadable_one(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for i in (1, 2, 3):
        write_pos(tmp_path / f"{i:04d}.pos", np.zeros((50, 4, 7), np.float32), 250)
    cut = tmp_path / "0002.pos"
    cut.write_bytes(cut.read_bytes()[:-10])
    code, out, err = _run(capsys, "info", str(tmp_path))
    assert code == 1 and "0001" in out and "0003" in out
    assert f"0002  unreadable: {cut}: byte " in out
    assert err == f"emacap info: error: {tmp_path}: 1 of 3 trials unreadable\n"
    code, out, _ = _run(capsys, "info", "--json", str(tmp_path))
    rep = json.loads(out)
    assert code == 1 and rep["n_unreadable"] == 1 and rep["duration_s"] == pytest.approx(0.4)
    assert "not a whole number" in rep["trials"][1]["error"]
    code, out, err = _run(capsys, "info", "--layout", "medina2022", str(tmp_path))
    assert code == 2 and out == "" and "--layout: 'medina2022' has 16 channels" in err


def test_info_bad_input_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.pos"
    bad.write_bytes(AG501.read_bytes()[:-3])
    code, out, err = _run(capsys, "info", str(bad))
    assert code == 1 and out == ""
    assert err.count("\n") == 1 and "Traceback" not in err
    assert str(bad) in err and f"byte {70 + 9 * 448}" in err


def _v002(lines: bytes) -> bytes:
    return b"AG50xDATA_V002\n" + b"%08d\n" % (24 + len(lines) + 2) + lines + b"\x00\x1a"


_GOLD = AG501.read_bytes()


# The bad-input list of the foundation issue, each at the command line.
@pytest.mark.parametrize(
    ("content", "offset"),
    [
        pytest.param(_GOLD[:9], 9, id="truncated-in-magic"),
        pytest.param(_GOLD[:3000], 70 + 6 * 448, id="truncated-data"),
        pytest.param(b"AG50xDATA_V00X\n" + _GOLD[15:], 0, id="wrong-magic"),
        pytest.param(_GOLD[:15] + b"00009999\n" + _GOLD[24:], 15, id="header-size-past-end"),
        pytest.param(_GOLD[:15] + b"00000050\n" + _GOLD[24:], 50, id="header-size-too-small"),
        pytest.param(_GOLD[:-5], 70 + 9 * 448, id="partial-sample"),
        pytest.param(_v002(b"NumberOfChannels=0\nSamplingFrequencyHz=250\n"), 41, id="0-channels"),
        pytest.param(_v002(b"NumberOfChannels=99\nSamplingFrequencyHz=250\n"), 41, id="99-chans"),
        pytest.param(_v002(b"NumberOfChannels=2\nSamplingFrequencyHz=2S0\n"), 63, id="rate-text"),
    ],
)
@pytest.mark.parametrize("command", ["info", "convert"])
def test_bad_pos_is_one_line_naming_file_and_byte(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: str, content: bytes, offset: int
) -> None:
    bad = tmp_path / "bad.pos"
    bad.write_bytes(content)
    argv = [str(bad)] if command == "info" else [str(bad), str(tmp_path / "out.mat")]
    code, out, err = _run(capsys, command, *argv)
    assert code == 1 and out == "" and "Traceback" not in err
    assert err.startswith(f"emacap {command}: error: {bad}: byte {offset}: ")
    assert err.count("\n") == 1
    assert not (tmp_path / "out.mat").exists()


@pytest.mark.parametrize("command", ["info", "convert"])
def test_lenient_warns_in_one_line_and_drops_the_partial_sample(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: str
) -> None:
    cut = tmp_path / "cut.pos"
    cut.write_bytes(_GOLD[:-5])
    out_pos = tmp_path / "out.pos"
    argv = [str(cut)] if command == "info" else [str(cut), str(out_pos)]
    code, out, err = _run(capsys, command, "--lenient", *argv)
    assert code == 0 and ("9 samples" if command == "info" else "9 frames") in out
    assert err.startswith(f"emacap {command}: warning: {cut}: byte {70 + 9 * 448}: ")
    assert "dropping the partial sample" in err and err.count("\n") == 1
    if command == "convert":
        assert read_pos(out_pos).n_samples == 9


@pytest.mark.parametrize("version", ["V002", "V003"])
def test_convert_round_trip_via_mview_and_est(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], version: str
) -> None:
    mat, est, back = tmp_path / "a.mat", tmp_path / "a.est", tmp_path / "a.pos"
    assert _run(capsys, "convert", str(AG501), str(mat))[0] == 0
    assert _run(capsys, "convert", str(mat), str(est), "--est-binary")[0] == 0
    code, out, _ = _run(capsys, "convert", str(est), str(back), "--version", version)
    assert code == 0 and "10 frames, 16 channels at 250 Hz" in out
    got, ref = read_pos(back), read_pos(AG501)
    assert got.header.version == version
    # mview drops rms; everything else survives the trip.
    np.testing.assert_array_equal(
        got.data[:, :, [0, 1, 2, 3, 4, 6]], ref.data[:, :, [0, 1, 2, 3, 4, 6]]
    )


def test_convert_mview_to_pos_writes_wav_and_layout(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, _ = _run(capsys, "convert", str(MAT), str(tmp_path / "0001.pos"))
    assert code == 0 and "0001.wav" in out
    rec = read_recording(tmp_path / "0001.pos")
    assert rec.audio is not None and rec.audio.shape == (114881, 1) and rec.rate_hz == 100.0
    v1 = tmp_path / "v1.pos"
    assert (
        _run(
            capsys, "convert", str(DATA / "ag50x" / "artk_ag500.pos"), str(v1), "--version", "V001"
        )[0]
        == 0
    )
    assert v1.read_bytes() == (DATA / "ag50x" / "artk_ag500.pos").read_bytes()


@pytest.mark.parametrize(
    "argv,code,match",
    [
        (["{AG501}", "{tmp}/x.xyz"], 2, "OUT: unknown extension '.xyz'"),
        (["{AG501}", "{tmp}/x.pos", "--layout", "nosuch"], 2, "--layout: no built-in layout"),
        (["{MAT}", "{tmp}/x.pos", "--version", "V001"], 2, "V001"),
        (["{AG501}", "{tmp}/x.mat", "--version", "V002"], 2, "--version"),
        (["{tmp}/missing.pos", "{tmp}/x.mat"], 1, "cannot read"),
        (["{AG501}", "{AG501}"], 2, "--force"),
    ],
)
def test_convert_errors_are_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], code: int, match: str
) -> None:
    args = [a.format(AG501=AG501, MAT=MAT, tmp=tmp_path) for a in argv]
    got, out, err = _run(capsys, "convert", *args)
    assert got == code and match in err and err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "x.pos").exists() and not (tmp_path / "x.mat").exists()


def test_info_warns_of_a_cut_wav_and_refuses_an_empty_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    write_wav(tmp_path / "0001.wav", np.full((4800, 2), 0.25, np.float32), 48000)
    write_pos(tmp_path / "0001.pos", np.zeros((25, 16, 7), np.float32), 250)
    whole = (tmp_path / "0001.wav").read_bytes()
    code, _, err = _run(capsys, "info", str(tmp_path / "0001.pos"))
    assert code == 0 and err == ""
    (tmp_path / "0001.wav").write_bytes(whole[:10_000])  # a recording cut off by a crash
    code, out, err = _run(capsys, "info", str(tmp_path / "0001.pos"))
    assert code == 0 and "2 ch at 48000 Hz, 0.052 s" in out  # (10000 - 44) / 4 frames
    assert err.startswith(f"emacap info: warning: {tmp_path / '0001.wav'}: byte 10000: truncated")
    assert "declares 19200 bytes" in err and err.count("\n") == 1
    empty = tmp_path / "empty"
    empty.mkdir()
    code, out, err = _run(capsys, "info", str(empty))
    assert code == 1 and out == "" and "no trials" in err and err.count("\n") == 1
    code, _, err = _run(capsys, "info", "--layout", "nosuch", str(tmp_path / "0001.pos"))
    assert code == 2 and err.startswith("emacap info: error: --layout: no built-in layout")


def test_info_progress_on_a_terminal(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import sys

    write_wav(tmp_path / "0001.wav", np.zeros((3 * 48000, 2), np.float32), 48000)
    write_pos(tmp_path / "0001.pos", np.zeros((750, 16, 7), np.float32), 250)
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    code, out, err = _run(capsys, "info", str(tmp_path / "0001.pos"))
    assert code == 0 and "3.000 s (750 samples)" in out
    assert "statistics" in err and "levels of 0001.wav" in err and "/3" in err  # 3 audio blocks
    monkeypatch.setattr(sys.stderr, "isatty", lambda: False)
    assert _run(capsys, "info", str(tmp_path / "0001.pos"))[2] == ""  # no bar in a pipe


def test_convert_json_and_the_wav_beside_out(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import sys

    out = tmp_path / "0001.pos"
    (tmp_path / "0001.wav").write_bytes(b"someone's audio")
    code, _, err = _run(capsys, "convert", str(MAT), str(out))
    assert code == 2 and "0001.wav exists" in err and "--force" in err and not out.exists()
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)  # the terminal shows the write
    code, stdout, err = _run(capsys, "convert", "--json", "--force", str(MAT), str(out))
    assert code == 0 and "writing 0001.pos" in err
    rep = json.loads(stdout)
    assert rep["written"] == [str(out), str(tmp_path / "0001.wav")]
    assert (rep["n_samples"], rep["n_channels"], rep["rate_hz"]) == (262, 8, 100.0)


def test_write_recording_then_info_of_written_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.warns(MetadataLossWarning, match="cannot hold audio"):  # EST has no audio
        write_recording(tmp_path / "m.est", read_recording(MAT))
    code, out, _ = _run(capsys, "info", str(tmp_path / "m.est"))
    assert code == 0 and "8 at 100 Hz" in out and "JAWL" in out


# --- issue 8: the description at the command line -----------------------------------


def test_info_of_a_head_corrected_pos_says_occlusal_with_names_and_roles(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 8 "done when": info of a head-corrected file says "occlusal frame", with the
    sensor names and roles of its source."""
    from emacap.recording_info import CoordinateFrame

    src = read_recording(AG501, layout="medina2022")
    src.info = src.info.replace(frame=CoordinateFrame.OCCLUSAL).with_step(
        "head_correct", {"ref_channels": [11, 12, 13]}
    )
    write_recording(tmp_path / "hc.pos", src)
    code, out, err = _run(capsys, "info", str(tmp_path / "hc.pos"))
    assert code == 0 and err == ""
    assert "layout medina2022, occlusal frame" in out
    assert "head_correct(ref_channels=[11, 12, 13])" in out
    medina = SensorLayout.builtin("medina2022")
    rows = [ln.split() for ln in out.splitlines() if ln[:2].strip().isdigit()]
    assert [(r[1], r[2]) for r in rows] == [(c.name, c.role.value) for c in medina]
    code, out, _ = _run(capsys, "info", "--json", str(tmp_path / "hc.pos"))
    rep = json.loads(out)
    assert rep["frame"] == "occlusal" and rep["info"]["frame"] == "occlusal"
    assert rep["info"]["provenance"]["sources"] == [str(tmp_path / "hc.pos"), str(AG501)]
    assert [c["role"] for c in rep["channels"]] == [c.role.value for c in medina]


def test_info_help_prints_one_percent_sign(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["info", "--help"])
    out = capsys.readouterr().out
    assert "% NaN" in out and "%%" not in out


def test_unknown_format_says_what_the_file_is_and_what_is_known(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for name, what in (("notes", "a file without a suffix"), ("a.xyz", "a .xyz file")):
        (tmp_path / name).write_bytes(b"\x01\x02 hello")
        code, out, err = _run(capsys, "info", str(tmp_path / name))
        assert code == 1 and "'none'" not in err and what in err
        assert ".pos (AG500/AG501 positions)" in err and ".tsv (NDI Wave export)" in err


def test_convert_onto_a_folder_is_a_clean_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = tmp_path / "out.pos"
    target.mkdir()  # a folder with a recording's name: --force must not try to replace it
    for extra in ([], ["--force"]):
        code, out, err = _run(capsys, "convert", str(AG501), str(target), *extra)
        assert code == 2 and err.count("\n") == 1 and ".tmp" not in err
        assert f"OUT: {target} is a folder" in err
    assert list(target.iterdir()) == []
    assert list(tmp_path.iterdir()) == [target]  # no temporary file left beside it


def test_an_empty_wav_beside_a_pos_is_a_warning_for_info(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    write_pos(tmp_path / "0001.pos", np.zeros((25, 4, 7), np.float32), 250)
    (tmp_path / "0001.wav").write_bytes(b"")  # left by a crash before the first block
    code, out, err = _run(capsys, "info", str(tmp_path / "0001.pos"))
    assert code == 0 and "25 samples" in out and "audio " not in out
    assert err.startswith("emacap info: warning: ") and "0001.wav" in err and err.count("\n") == 1
    with pytest.warns(UserWarning, match="without audio"):
        assert read_recording(tmp_path / "0001.pos").audio is None


def test_convert_header_only_pos_to_est_is_an_empty_track(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    write_pos(tmp_path / "h.pos", np.zeros((0, 4, 7), np.float32), 250.0)
    code, out, err = _run(capsys, "convert", str(tmp_path / "h.pos"), str(tmp_path / "h.est"))
    assert code == 0 and "internal error" not in err and "0 frames" in out
    from emacap.formats.est import read_est

    t = read_est(tmp_path / "h.est")
    assert t.n_frames == 0 and len(t.channel_names) == 4 * 7
    code, _, err = _run(capsys, "info", str(tmp_path / "h.est"))
    assert code == 1 and "fewer than 2 frames" in err and err.count("\n") == 1


def test_lenient_at_the_command_line_reads_what_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "noise.pos"
    bad.write_bytes(np.random.default_rng(8).bytes(49 * 12 * 7 * 4))
    for command, argv in (("info", [str(bad)]), ("convert", [str(bad), str(tmp_path / "o.mat")])):
        code, out, err = _run(capsys, command, *argv)
        assert code == 1 and out == "" and err.count("\n") == 1
        assert f"{bad}: byte " in err and "no articulograph's value" in err
        assert "(--lenient reads it anyway)" in err
        code, out, err = _run(capsys, command, *argv, "--lenient")
        assert code == 0 and "warning:" in err and "kept as read" in err


def test_convert_tsv_keeps_the_measid_gap(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 8: convert of Example3.tsv wrote contiguous frames, every frame after
    MeasId 105 -> 107 10 ms early."""
    tsv = DATA / "ndi_wave" / "Example3.tsv"
    code, out, err = _run(capsys, "convert", str(tsv), str(tmp_path / "w.pos"))
    assert code == 0 and err == ""
    rows = [ln.split("\t") for ln in tsv.read_text("latin-1").splitlines()[1:] if ln.strip()]
    by_id = {int(float(r[1])): r for r in rows}
    first = min(by_id)
    pos = read_pos(tmp_path / "w.pos").data
    assert pos.shape[0] == max(by_id) - first + 1 == len(rows) + 1
    assert np.isnan(pos[106 - first, :, :3]).all()
    for meas in (107, max(by_id)):  # sample index = MeasId - first: at 100 Hz, on time
        assert pos[meas - first, 0, 0] == pytest.approx(float(by_id[meas][5]), abs=1e-6)


def test_convert_never_replaces_an_existing_file_without_force(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for suffix in (".pos", ".mat", ".est", ".tsv"):
        out = tmp_path / f"x{suffix}"
        out.write_bytes(b"precious")
        code, _, err = _run(capsys, "convert", str(AG501), str(out))
        assert code == 2 and "--force" in err and out.read_bytes() == b"precious"
        code, _, _ = _run(capsys, "convert", "--force", str(AG501), str(out))
        assert code == 0 and out.read_bytes() != b"precious"


def test_a_layout_that_does_not_fit_names_the_option_and_the_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    write_amp(tmp_path / "a.amp", np.ones((5, 2, 9)), 250, np.full((2, 9), 1.5))
    write_pos(tmp_path / "p.pos", np.zeros((5, 2, 7), np.float32), 250)
    for name in ("a.amp", "p.pos"):
        code, _, err = _run(capsys, "info", "--layout", "medina2022", str(tmp_path / name))
        assert code == 2 and err.count("\n") == 1
        assert f"error: --layout: 'medina2022' has 16 channels, {tmp_path / name} has 2" in err


@pytest.mark.parametrize("suffix,args", [(".mat", ()), (".est", ("--est-binary",))])
def test_convert_to_mat_and_est_holds_no_copy_of_the_file(
    tmp_path: Path, suffix: str, args: tuple[str, ...]
) -> None:
    """Peak RSS of the CLI child: the mapped input and a block, no copy of the samples.

    Before, ``recording_to_track`` copied the samples once (2 x the file) and
    savemat held the whole struct and its compressed bytes (about 4 x).
    Binary EST shares the ascii writer's block loop and is fast.
    """
    from test_memory_bounds import _peak_mb, _trial

    def run(path: Path) -> float:
        return _peak_mb("convert", str(path), str(path.with_suffix(suffix)), *args)

    baseline = run(_trial(tmp_path / "short.pos", 1.0, 250.0))
    big = _trial(tmp_path / "long.pos", 1200.0, 250.0)  # 20 minutes, 134 MB
    peak = run(big)
    file_mb = big.stat().st_size / 2**20
    assert peak <= baseline + 1.25 * file_mb + 24, (
        f"convert to {suffix}: peak {peak:.0f} MB on a {file_mb:.0f} MB file, baseline {baseline:.0f} MB"
    )
