"""A lab's AG501 folder as Carstens' own recorder writes it, made from emacap's simulator.

:func:`write_carstens_folder` writes ``0001.pos`` + ``0001.wav`` … and nothing
else (no ``session.json``, no ``layout.toml`` unless asked):

* ``NNNN.pos``: ``AG50xDATA_V003`` with the Carstens software's own header keys
  (:func:`carstens_header`) and none of emacap's (no ``ChannelNames``,
  ``ChannelRoles``, ``EmacapInfo``); 16 channels at 250 Hz in the device frame;
  the lab's unplugged channels 10–16 are exactly 0 (positions, angles, rms).
* ``NNNN.wav``: what the AG501 itself records, sample-locked to its sweeps:
  mono 16-bit, ``frames × 192 + trailing`` samples at 48 kHz, sample ``k·192``
  the instant of frame ``k`` (the simulator's clock with no offset and no
  drift). ``audio_rate`` / ``audio_frames`` make the faulty cases: a .wav of
  another rate, or one that covers only part of the frames.
* ``clicks``: frames ``k`` whose audio sample ``k·(audio_rate/250)`` gets a
  short click (one sample at +0.95, the loudest in the track, then one at -0.475), to check the
  audio/EMA alignment downstream.

The lab layout (:data:`LAB_LAYOUT_TOML`, :func:`lab_layout`) differs from
emacap's default medina2022: references on channels 1–3 (right mastoid, left
mastoid, nose), tongue, lips and jaw on 4–9, channels 10–16 unplugged.

About the header keys: the key names (``sweepsaver.version``, ``recorded``,
``calcpos.version``/``.timestamp``, ``normpos.version``/``.timestamp``,
``normpos.<filter>=<sockets>``, ``normpos.Taxonomic_Distance_Mean``/``_StdDev``)
are those a public R reader of AG501 ``.pos`` headers parses; no real header was
at hand, so the values (build strings, dates, filter names, the
``calcpos.*`` filter lines) are plausible, not copied from a device.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from emacap.formats.pos import write_pos
from emacap.formats.wav import write_wav
from emacap.model import ChannelRole, SensorLayout
from emacap.simulators import SimConfig, simulate_trial

RATE = 250.0
AUDIO_RATE = 48000
N_CHANNELS = 16
CLICK = 0.95

#: The lab's layout file, in today's SensorLayout TOML ([[channels]] in channel
#: order). Each entry also names its 1-based ``channel`` and ``aliases``: today's
#: reader ignores both keys, the extended layout schema reads them.
LAB_LAYOUT_TOML = """\
name = "lab_ag501"
description = "A lab's AG501 placement: references on 1-3, tongue, lips and jaw on 4-9, 10-16 unplugged"

[[channels]]
channel = 1
name = "RM"
role = "reference"
aliases = ["RMA"]
description = "right mastoid"

[[channels]]
channel = 2
name = "LM"
role = "reference"
aliases = ["LMA"]
description = "left mastoid"

[[channels]]
channel = 3
name = "NOSE"
role = "reference"
aliases = ["NAS"]
description = "nose bridge (nasion)"

[[channels]]
channel = 4
name = "TT"
role = "articulator"
description = "tongue tip"

[[channels]]
channel = 5
name = "TB"
role = "articulator"
description = "tongue blade"

[[channels]]
channel = 6
name = "TD"
role = "articulator"
description = "tongue dorsum"

[[channels]]
channel = 7
name = "UL"
role = "articulator"
description = "upper lip"

[[channels]]
channel = 8
name = "LL"
role = "articulator"
description = "lower lip"

[[channels]]
channel = 9
name = "JAW"
role = "articulator"
aliases = ["LI"]
description = "jaw: lower medial incisors"
""" + "".join(
    f'\n[[channels]]\nchannel = {c}\nname = "Ch{c}"\nrole = "unused"\ndescription = "unplugged"\n'
    for c in range(10, 17)
)

#: The lab layout's names per 1-based channel.
LAB_CHANNELS: dict[int, str] = {
    1: "RM", 2: "LM", 3: "NOSE", 4: "TT", 5: "TB", 6: "TD", 7: "UL", 8: "LL", 9: "JAW",
    **{c: f"Ch{c}" for c in range(10, 17)},
}  # fmt: skip
#: The channels the lab leaves unplugged (1-based): all zeros in its .pos.
UNPLUGGED = tuple(range(10, 17))


def lab_layout() -> SensorLayout:
    """The lab's layout as emacap reads :data:`LAB_LAYOUT_TOML`."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib  # type: ignore[no-redef]
    return SensorLayout.from_dict(tomllib.loads(LAB_LAYOUT_TOML), "<lab layout>")


def write_lab_layout(path: str | Path) -> Path:
    """Write :data:`LAB_LAYOUT_TOML` to ``path`` (a ``.toml`` file); returns it."""
    p = Path(path)
    p.write_text(LAB_LAYOUT_TOML, "utf-8")
    return p


def carstens_header(trial: int, seed: int = 0) -> dict[str, str]:
    """The Carstens software's header lines of trial ``trial`` (1-based), after the two
    required ones. See the module docstring: plausible values under real key names."""
    minute = (seed * 7 + trial) % 60
    return {
        "sweepsaver.version": "2.5.4 build 1873",
        "recorded": f"2023-03-14 10:{minute:02d}:31",
        "calcpos.version": "2.5.2 build 1052",
        "calcpos.timestamp": f"2023-03-14 11:{minute:02d}:10",
        "calcpos.filter": "KalmanSmoother",
        "normpos.version": "2.4.1 build 731",
        "normpos.timestamp": f"2023-03-14 11:{minute:02d}:44",
        "normpos.Reference": "1,2,3",
        "normpos.Lowpass20Hz": "4,5,6,7,8,9",
        "normpos.Taxonomic_Distance_Mean": f"{0.41 + 0.01 * trial:.4f}",
        "normpos.Taxonomic_Distance_StdDev": "0.0873",
    }


@dataclass
class CarstensTrial:
    """What one written trial really holds."""

    stem: str
    pos: Path
    wav: Path
    frames: int
    audio_samples: int
    audio_rate: int
    header: dict[str, str]
    #: Noise-free head-frame positions (frames, 16, 3) mm, NaN on unplugged channels.
    positions_head: np.ndarray
    #: Head-to-device rotation (frames, 3, 3) and translation (frames, 3) mm.
    head_rotation: np.ndarray
    head_translation: np.ndarray
    #: Audio sample of each click (frame k → k·audio_rate/250).
    click_samples: tuple[int, ...]


@dataclass
class CarstensFolder:
    """The ground truth of :func:`write_carstens_folder`."""

    path: Path
    #: Channel names per 1-based channel, as the lab names them.
    channels: dict[int, str]
    unplugged: tuple[int, ...]
    trials: list[CarstensTrial]
    layout_path: Path | None


def write_carstens_folder(
    path: str | Path,
    *,
    n_trials: int = 3,
    frames: int = 896,
    layout: SensorLayout | None = None,
    trailing: int = 6,
    audio_rate: int = AUDIO_RATE,
    audio_frames: int | None = None,
    clicks: tuple[int, ...] = (),
    speech: bool = True,
    head_motion: bool = True,
    seed: int = 0,
    write_layout: bool = False,
    overrides: dict[int, dict[str, Any]] | None = None,
) -> CarstensFolder:
    """Write ``n_trials`` Carstens trials ``0001.pos``/``0001.wav`` … into ``path``.

    Parameters
    ----------
    frames:
        EMA frames per trial (896: 3.584 s, as a real trial).
    layout:
        The placement (default :func:`lab_layout`); its ``unused`` channels are
        written as exact zeros.
    trailing:
        Audio samples after the last frame's ``frames × 192`` (a real .wav has 6).
    audio_rate:
        The .wav's rate; anything but 48000 is the "another rate" fault: the
        audio is simulated at that rate, ``round(audio_frames × rate/250) +
        trailing`` samples long.
    audio_frames:
        Frames the .wav covers (default ``frames``): fewer makes it too short.
    clicks:
        Frames whose audio sample gets a click (see the module docstring).
    speech, head_motion:
        Passed to the simulator (``speech=False``: a silent audio track, the
        clicks alone).
    write_layout:
        Also write :data:`LAB_LAYOUT_TOML` as ``path/layout.toml`` (a lab that
        keeps its layout beside its trials; by default there is none).
    overrides:
        Per 1-based trial number, keyword arguments that replace the ones above
        for that trial alone (``{2: {"audio_rate": 44100}}``).
    """
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    lay = layout or lab_layout()
    if lay.n_channels != N_CHANNELS:
        raise ValueError(f"an AG501 has {N_CHANNELS} channels, layout {lay.name!r} has "
                         f"{lay.n_channels}")
    trials = []
    for i in range(n_trials):
        opts: dict[str, Any] = {
            "frames": frames, "trailing": trailing, "audio_rate": audio_rate,
            "audio_frames": audio_frames, "clicks": clicks, "speech": speech,
            "head_motion": head_motion,
        }  # fmt: skip
        opts.update((overrides or {}).get(i + 1, {}))
        trials.append(_write_trial(out, i + 1, lay, seed + i, **opts))
    layout_path = write_lab_layout(out / "layout.toml") if write_layout else None
    return CarstensFolder(out, dict(enumerate(lay.names, start=1)),
                          tuple(i + 1 for i in lay.indices(ChannelRole.UNUSED)),
                          trials, layout_path)  # fmt: skip


def _write_trial(
    out: Path, number: int, lay: SensorLayout, seed: int, *, frames: int, trailing: int,
    audio_rate: int, audio_frames: int | None, clicks: tuple[int, ...], speech: bool,
    head_motion: bool,
) -> CarstensTrial:  # fmt: skip
    covered = frames if audio_frames is None else audio_frames
    per_frame = audio_rate / RATE
    n_audio = int(round(covered * per_frame)) + trailing
    # One frame more than needed, so the audio is simulated past the last sample kept.
    seconds = (max(frames, covered) + 1 + int(np.ceil(trailing / per_frame))) / RATE
    cfg = SimConfig(seed=seed, rate_hz=RATE, layout=lay, audio_rate_hz=float(audio_rate),
                    speech=speech, head_motion=head_motion)  # fmt: skip
    rec, truth = simulate_trial(cfg, seconds)
    data = rec.frames.to_pos_array()[:frames].copy()
    unused = lay.indices(ChannelRole.UNUSED)
    data[:, unused, :6] = 0.0  # an unplugged AG501 channel: positions, angles and rms 0
    data[:, :, 6] = 0.0
    stem = f"{number:04d}"
    header = carstens_header(number, seed)
    pos = out / f"{stem}.pos"
    write_pos(pos, data, RATE, version="V003", extra_fields=header)
    assert rec.audio is not None
    audio = np.asarray(rec.audio[:n_audio, 0], np.float64).copy()  # the speech channel: mono
    if not speech:
        audio[:] = 0.0
    click_samples = tuple(int(round(k * per_frame)) for k in clicks)
    for s in click_samples:
        if s + 1 < len(audio):
            audio[s], audio[s + 1] = CLICK, -CLICK / 2
    wav = out / f"{stem}.wav"
    write_wav(wav, audio.astype(np.float32), audio_rate, "PCM_16")
    return CarstensTrial(
        stem=stem, pos=pos, wav=wav, frames=frames, audio_samples=len(audio),
        audio_rate=audio_rate, header=header,
        positions_head=np.asarray(truth.positions_head[:frames]),
        head_rotation=np.asarray(truth.head_rotation[:frames]),
        head_translation=np.asarray(truth.head_translation[:frames]),
        click_samples=click_samples,
    )  # fmt: skip
