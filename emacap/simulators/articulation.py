"""Speech-like articulation: phone targets, their sequencing, and the vocal-tract geometry.

The articulators are driven by a small vector of *articulatory parameters*
(:data:`PARAMS`): jaw opening, tongue-dorsum and tongue-tip offsets, blade
grooving, lip heights, protrusion and spreading, plus the voice source
(voicing, frication, nasality, F0, loudness). A :class:`PhoneSequencer` turns
a seeded random stream of syllables into piecewise-constant parameter
*targets*, one per phone; consonants specify only the articulators they use,
so the rest coarticulate (they are interpolated between the neighbouring
phones' targets). :mod:`emacap.simulators.motion` smooths the targets with
critically damped second-order dynamics, and :func:`sensor_geometry` maps
parameters to sensor positions.

Head frame (all positions here): millimetres, origin at the incisal edge of
the upper medial incisors, x anterior, y to the subject's left, z up; the x–y
plane is the occlusal plane, the x–z plane the midsagittal plane. This is the
occlusal convention :mod:`emacap.calibration` recovers from a biteplate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import UsageError
from ..sensors import canonical_name

__all__ = [
    "PARAMS",
    "P",
    "TIME_CONSTANTS_S",
    "REST",
    "PHONES",
    "Phone",
    "PhoneSequencer",
    "SENSOR_NAMES",
    "canonical_sensor",
    "sensor_geometry",
    "Geometry",
    "palate_height",
    "RIGID",
    "biteplate_sensors",
    "rest_position",
    "check_layout_names",
]

#: Articulatory and source parameters, in column order. Units: jaw in degrees of
#: opening; tongue and lip offsets in mm (head frame); voice/fric/nasal 0..1;
#: tly is a small lateral (y) shift of tongue and lips, mm, as real tongues are
#: not perfectly midsagittal; ffreq (frication resonance) in kHz; f0 in Hz; gain 0..1 (loudness).
PARAMS: tuple[str, ...] = (
    "jaw", "tdx", "tdz", "ttx", "ttz", "lat", "llz", "ulz", "pro", "spr", "tly",
    "voice", "fric", "ffreq", "nasal", "f0", "gain",
)  # fmt: skip


class P:
    """Column index of each parameter in :data:`PARAMS`."""

    JAW, TDX, TDZ, TTX, TTZ, LAT, LLZ, ULZ, PRO, SPR, TLY = range(11)
    VOICE, FRIC, FFREQ, NASAL, F0, GAIN = range(11, 17)
    N = 17
    ARTICULATORY = slice(0, 11)


#: Time constant (s) of the critically damped dynamics per parameter: the tongue
#: tip and lips are quicker than the tongue body, which is quicker than the jaw.
TIME_CONSTANTS_S: tuple[float, ...] = (
    0.026, 0.024, 0.024, 0.024, 0.024, 0.02, 0.013, 0.016, 0.022, 0.022, 0.03,
    0.006, 0.006, 0.01, 0.012, 0.04, 0.05,
)  # fmt: skip

#: Rest posture (pauses): jaw nearly closed, lips lightly together, silent.
REST: np.ndarray = np.array(
    [1.0, 0.0, -1.0, 0.0, -1.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0, 0, 5.0, 0, 0.0, 0.0]
)


@dataclass(frozen=True)
class Phone:
    """One phone: its targets (only the parameters it constrains), mean duration, weight."""

    symbol: str
    vowel: bool
    targets: dict[str, float]
    duration_s: float
    weight: float


def _v(sym: str, dur: float, w: float, **t: float) -> Phone:
    base = {"jaw": 4.0, "tdx": 0.0, "tdz": 0.0, "ttx": 0.0, "ttz": 0.0, "lat": 0.0}
    base.update({"llz": 0.0, "ulz": 0.0, "pro": 0.0, "spr": 0.0, "tly": 0.0})
    base.update({"voice": 1.0, "fric": 0.0})
    base.update({"nasal": 0.0})
    base.update(t)
    return Phone(sym, True, base, dur, w)


def _c(sym: str, dur: float, w: float, voice: float, **t: float) -> Phone:
    base = {"voice": voice, "fric": 0.0, "nasal": 0.0}
    base.update(t)
    return Phone(sym, False, base, dur, w)


# Targets are offsets from a neutral (schwa-like) tongue, in mm and degrees.
# Alveolars aim the tip above the palate so it makes firm contact (the palate
# clamps it); bilabials aim the lower lip past the upper one likewise.
PHONES: tuple[Phone, ...] = (
    _v("i", 0.10, 6, jaw=2.0, tdx=7, tdz=7, ttx=3, ttz=3, spr=4, pro=-1, ulz=1),
    _v("I", 0.08, 8, jaw=3.0, tdx=5, tdz=4, ttx=2, ttz=2, spr=2),
    _v("e", 0.11, 5, jaw=5.0, tdx=5, tdz=2, ttx=2, ttz=0, spr=2),
    _v("ae", 0.13, 4, jaw=9.0, tdx=3, tdz=-5, ttx=1, ttz=-4, spr=2, ulz=2),
    _v("a", 0.13, 5, jaw=10.0, tdx=-6, tdz=-7, ttx=-3, ttz=-5, ulz=2),
    _v("O", 0.12, 3, jaw=8.0, tdx=-7, tdz=-3, ttx=-3, ttz=-3, pro=3, spr=-2),
    _v("o", 0.11, 3, jaw=5.0, tdx=-6, tdz=0, ttx=-2, pro=4, spr=-3),
    _v("u", 0.10, 3, jaw=2.5, tdx=-4, tdz=6, ttx=-2, pro=6, spr=-4, ulz=-1),
    _v("U", 0.08, 2, jaw=3.0, tdx=-3, tdz=3, pro=3, spr=-2),
    _v("@", 0.06, 10, jaw=4.0),
    _v("3", 0.11, 3, jaw=4.0, tdx=-2, tdz=2, ttx=-6, ttz=6, pro=2),
    _c("p", 0.09, 4, 0.0, jaw=3.0, llz=10, ulz=-4),
    _c("b", 0.07, 4, 0.6, jaw=3.0, llz=10, ulz=-4),
    _c("m", 0.07, 5, 1.0, jaw=3.0, llz=10, ulz=-4, nasal=1.0),
    _c("f", 0.10, 3, 0.0, jaw=2.5, llz=6, pro=-2, ulz=1.5, fric=0.5, ffreq=7.0),
    _c("v", 0.07, 3, 1.0, jaw=2.5, llz=6, pro=-2, ulz=1.5, fric=0.3, ffreq=7.0),
    _c("T", 0.09, 1, 0.0, jaw=3.0, ttx=11, ttz=4, fric=0.35, ffreq=7.5),
    _c("D", 0.05, 5, 1.0, jaw=3.0, ttx=10, ttz=4, fric=0.2, ffreq=7.5),
    _c("t", 0.07, 10, 0.0, jaw=2.0, ttx=6, ttz=10),
    _c("d", 0.06, 6, 0.6, jaw=2.0, ttx=6, ttz=10),
    _c("n", 0.06, 9, 1.0, jaw=2.5, ttx=6, ttz=10, nasal=1.0),
    _c("s", 0.11, 9, 0.0, jaw=1.5, ttx=7, ttz=8, lat=3, fric=1.0, ffreq=6.0),
    _c("z", 0.08, 4, 1.0, jaw=1.5, ttx=7, ttz=8, lat=3, fric=0.7, ffreq=6.0),
    _c("S", 0.11, 2, 0.0, jaw=2.0, ttx=2, ttz=9, pro=4, fric=1.0, ffreq=3.2),
    _c("tS", 0.12, 1, 0.0, jaw=2.0, ttx=3, ttz=10, pro=4, fric=0.8, ffreq=3.5),
    _c("l", 0.07, 6, 1.0, jaw=3.0, ttx=6, ttz=9, lat=-3),
    _c("r", 0.07, 6, 1.0, jaw=3.0, tdx=-3, ttx=-4, ttz=6, pro=3),
    _c("w", 0.07, 3, 1.0, tdx=-4, tdz=5, llz=3, pro=7, spr=-5),
    _c("j", 0.06, 2, 1.0, tdx=7, tdz=9, ttx=2, ttz=4),
    _c("k", 0.08, 6, 0.0, jaw=3.0, tdx=-1, tdz=16),
    _c("g", 0.07, 2, 0.6, jaw=3.0, tdx=-1, tdz=16),
    _c("N", 0.07, 2, 1.0, jaw=3.0, tdx=-1, tdz=16, nasal=1.0),
    _c("h", 0.07, 3, 0.0, jaw=4.0, fric=0.25, ffreq=1.6),
)

_VOWELS = tuple(p for p in PHONES if p.vowel)
_CONSONANTS = tuple(p for p in PHONES if not p.vowel)


def _target_row(phone: Phone) -> np.ndarray:
    """(P.N,) float64 targets; NaN where the phone leaves a parameter free."""
    row = np.full(P.N, np.nan)
    for name, value in phone.targets.items():
        row[PARAMS.index(name)] = value
    if np.isnan(row[P.FFREQ]):
        row[P.FFREQ] = 5.0
    return row


_VOWEL_ROWS = np.array([_target_row(p) for p in _VOWELS])
_CONS_ROWS = np.array([_target_row(p) for p in _CONSONANTS])
_VOWEL_P = np.array([p.weight for p in _VOWELS]) / sum(p.weight for p in _VOWELS)
_CONS_P = np.array([p.weight for p in _CONSONANTS]) / sum(p.weight for p in _CONSONANTS)
_VOWEL_DUR = np.array([p.duration_s for p in _VOWELS])
_SCHWA_ROW = _VOWEL_ROWS[[p.symbol for p in _VOWELS].index("@")]
_CONS_DUR = np.array([p.duration_s for p in _CONSONANTS])


class PhoneSequencer:
    """An endless seeded stream of utterances and pauses, as target segments.

    Each call of :meth:`next_utterance` returns the segments of one pause
    followed by one utterance (3–9 words of 1–3 syllables, (C)(C)V(C)(C)),
    with per-utterance speaking rate, loudness and an F0 contour that declines
    over the utterance and rises on stressed vowels.

    Parameters
    ----------
    rng:
        The generator; the sequencer consumes it in a fixed order, so equal
        seeds give equal speech.
    speech:
        False: only pauses at the rest posture (silence).
    """

    def __init__(self, rng: np.random.Generator, speech: bool = True) -> None:
        self.rng = rng
        self.speech = speech
        self.f0_base = float(rng.uniform(100.0, 220.0))
        self.first = True

    def next_utterance(self) -> tuple[np.ndarray, np.ndarray]:
        """Durations (m,) s and targets (m, P.N) of the next pause and utterance."""
        rng = self.rng
        rest = REST.copy()
        rest[P.F0] = self.f0_base
        pause = rng.uniform(0.3, 0.6) if self.first else rng.uniform(0.25, 1.2)
        self.first = False
        if not self.speech:
            return np.array([5.0]), rest[None, :]
        rows = [rest]
        durs = [pause]
        stressed = [False]
        for _ in range(int(rng.integers(3, 10))):
            for syl in range(int(rng.integers(1, 4))):
                stress = syl == 0 and rng.random() < 0.7
                for _ in range(int(rng.choice(3, p=[0.2, 0.65, 0.15]))):
                    rows.append(self._consonant(durs))
                    stressed.append(False)
                rows.append(self._vowel(durs, stress))
                stressed.append(stress)
                for _ in range(int(rng.choice(3, p=[0.45, 0.45, 0.1]))):
                    rows.append(self._consonant(durs))
                    stressed.append(False)
            if rng.random() < 0.06:  # a short hesitation between words
                rows.append(rest.copy())
                durs.append(rng.uniform(0.1, 0.25))
                stressed.append(False)
        targets = np.array(rows)
        durations = np.array(durs) * rng.uniform(0.85, 1.2)  # speaking rate
        durations[0] = pause
        _fill_free(targets)
        self._prosody(targets, np.array(stressed))
        return durations, targets

    def _vowel(self, durs: list[float], stress: bool) -> np.ndarray:
        rng = self.rng
        i = int(rng.choice(len(_VOWELS), p=_VOWEL_P))
        row = _VOWEL_ROWS[i].copy()
        art = P.ARTICULATORY
        row[art] += rng.normal(0.0, 0.8, 11)
        if not stress:  # reduction: unstressed vowels are nearer schwa and shorter
            row[art] = 0.6 * row[art] + 0.4 * _SCHWA_ROW[art]
        dur = _VOWEL_DUR[i] * (1.35 if stress else 0.8)
        durs.append(float(dur * rng.lognormal(0.0, 0.25)))
        return row

    def _consonant(self, durs: list[float]) -> np.ndarray:
        rng = self.rng
        i = int(rng.choice(len(_CONSONANTS), p=_CONS_P))
        row = _CONS_ROWS[i].copy()
        art = row[P.ARTICULATORY]
        free = np.isnan(art)
        art[~free] += rng.normal(0.0, 0.6, int((~free).sum()))
        row[P.ARTICULATORY] = art
        durs.append(float(_CONS_DUR[i] * rng.lognormal(0.0, 0.25)))
        return row

    def _prosody(self, targets: np.ndarray, stressed: np.ndarray) -> None:
        rng = self.rng
        m = len(targets)
        progress = np.arange(m) / max(m - 1, 1)
        f0 = self.f0_base * rng.uniform(0.95, 1.1) * (1.0 - 0.18 * progress)
        f0 = f0 * np.where(stressed, rng.uniform(1.05, 1.2, m), 1.0)
        targets[1:, P.F0] = f0[1:]
        targets[1:, P.GAIN] = rng.uniform(0.6, 1.0)
        targets[0, P.F0] = self.f0_base
        targets[0, P.GAIN] = 0.0



def _fill_free(targets: np.ndarray) -> None:
    """Give free (NaN) targets the value interpolated between the neighbouring phones'."""
    idx = np.arange(len(targets))
    for j in range(targets.shape[1]):
        col = targets[:, j]
        bad = np.isnan(col)
        if bad.any():
            col[bad] = np.interp(idx[bad], idx[~bad], col[~bad])


# --- geometry ------------------------------------------------------------

#: Rest positions (head frame, mm) of every sensor the simulator knows.
_REST_POS: dict[str, tuple[float, float, float]] = {
    "TD": (-46.0, 0.0, 3.0),
    "TB": (-31.0, 0.0, 2.0),
    "BR": (-29.0, -9.0, 0.0),
    "BL": (-29.0, 9.0, 0.0),
    "TT": (-15.0, 0.0, -2.0),
    "UL": (9.0, 0.0, 9.0),
    "LL": (7.0, 0.0, -9.0),
    "LC": (-6.0, -25.0, -2.0),  # the right corner, as Medina et al.'s LC (y is left)
    "LCL": (-6.0, 25.0, -2.0),
    "LI": (-3.0, 0.0, -15.0),
    "LJ": (-16.0, 19.0, -12.0),
    "RJ": (-16.0, -19.0, -12.0),
    "UI": (-2.0, 0.0, 8.0),
    "LMA": (-95.0, 55.0, 15.0),
    "RMA": (-95.0, -55.0, 15.0),
    "NAS": (20.0, 0.0, 75.0),
    "BPF": (10.0, 0.0, 0.0),
    "BPL": (-30.0, 20.0, 0.0),
    "BPR": (-30.0, -20.0, 0.0),
}

#: Sensors that move with the skull (references and biteplate).
RIGID = ("UI", "LMA", "RMA", "NAS", "BPF", "BPL", "BPR")
#: Every sensor name the simulator can place.
SENSOR_NAMES: tuple[str, ...] = tuple(_REST_POS)
_BITEPLATE = ("BPF", "BPL", "BPR")

_JAW_PIVOT = np.array([-80.0, 0.0, 18.0])  # temporomandibular joint (midline projection)
_JAW_PROTRUSION = 0.6  # mm of jaw protrusion per mm of lip protrusion (rounding, /S/)
_TONGUE = ("TD", "TB", "BR", "BL", "TT")
# Share of the jaw's displacement each soft-tissue sensor is carried along with.
_JAW_COUPLING = {"TD": 0.5, "TB": 0.65, "BR": 0.65, "BL": 0.65, "TT": 0.8, "LL": 0.85}
_JAW_COUPLING.update({"LC": 0.6, "LCL": 0.6, "LI": 1.0, "LJ": 1.0, "RJ": 1.0})
_LIP_CONTACT_MM = 17.0  # UL–LL sensor distance (z) at which the lips touch
_CONTACT_CLEARANCE_MM = 2.5  # sensor-to-palate distance at tongue–palate contact


def canonical_sensor(name: str) -> str | None:
    """The simulator's name for a channel label (the vocabulary's,
    :func:`emacap.sensors.canonical_name`), or ``None`` if it cannot place it."""
    key = canonical_name(name)
    return key if key in _REST_POS else None


def rest_position(name: str) -> np.ndarray:
    """(3,) head-frame rest position, mm, of a canonical sensor name."""
    return np.array(_REST_POS[name], dtype=np.float64)


def biteplate_sensors() -> tuple[str, ...]:
    """Names of the biteplate sensors (front, left, right), placed on unused channels."""
    return _BITEPLATE


def palate_height(x: np.ndarray, y: np.ndarray | float = 0.0) -> np.ndarray:
    """Height z (mm) of the hard and soft palate above head-frame point (x, y).

    A smooth vault from the alveolar ridge (x ≈ −8) to the velum (x ≈ −60),
    lower towards the sides (teeth line at |y| ≈ 20).
    """
    x = np.asarray(x, dtype=np.float64)
    xs = np.array([0.0, -5.0, -10.0, -20.0, -32.0, -45.0, -58.0, -70.0])
    zs = np.array([-2.0, 5.0, 11.0, 16.0, 18.0, 16.0, 11.0, 5.0])
    mid = np.interp(-x, -xs, zs)
    return mid - 0.02 * np.asarray(y) ** 2


def _softmin(a: np.ndarray, b: np.ndarray, width: float) -> np.ndarray:
    """Smooth min(a, b) within about ``width`` of the corner (tissue compresses a little)."""
    return -width * np.logaddexp(-a / width, -b / width)


@dataclass
class Geometry:
    """Sensor positions and vocal-tract measures for ``n`` parameter vectors.

    Attributes
    ----------
    positions : (n, s, 3) float64
        Head-frame positions, mm, of the requested sensors.
    orientation : (n, s, 3) float64
        Unit coil-axis vectors in the head frame.
    lip_aperture : (n,) float64
        Vertical lip opening, mm (0 = closed).
    constriction : (n,) float64
        Narrowest opening of the tract (lips, tongue tip or dorsum to palate), mm.
    """

    positions: np.ndarray
    orientation: np.ndarray
    lip_aperture: np.ndarray
    constriction: np.ndarray


def _jaw_rotate(points: np.ndarray, jaw_deg: np.ndarray, protrusion: np.ndarray) -> np.ndarray:
    """Displacement (n, 3) of head-frame point ``points`` (3,) carried by the jaw:
    opening by ``jaw_deg`` (n,) degrees and protrusion by ``protrusion`` (n,) mm."""
    th = np.radians(jaw_deg)
    rel = points - _JAW_PIVOT
    c, s = np.cos(th), np.sin(th)
    # Opening turns the mandible down about the y axis (anterior points descend).
    x = c * rel[0] + s * rel[2]
    z = -s * rel[0] + c * rel[2]
    dx = x - rel[0]
    return np.stack([dx + protrusion, np.zeros_like(dx), z - rel[2]], axis=-1)


def sensor_geometry(params: np.ndarray, names: tuple[str, ...] | list[str]) -> Geometry:
    """Positions of sensors ``names`` (canonical names) for parameters ``params``.

    Parameters
    ----------
    params : (n, P.N) float64
        Articulatory parameters (:data:`PARAMS`), e.g. from
        :meth:`emacap.simulators.motion.MotionStream.sample`.
    names:
        Canonical sensor names (:func:`canonical_sensor`).

    Returns
    -------
    Geometry
        Head-frame positions (mm) and coil orientations of those sensors, and
        the lip aperture and tract constriction (mm) that drive the audio.
    """
    params = np.atleast_2d(params)
    n = params.shape[0]
    jaw = params[:, P.JAW]
    td = np.stack([params[:, P.TDX], np.zeros(n), params[:, P.TDZ]], axis=-1)
    tt = np.stack([params[:, P.TTX], np.zeros(n), params[:, P.TTZ]], axis=-1)
    lat, pro, spr = params[:, P.LAT], params[:, P.PRO], params[:, P.SPR]
    lateral = np.stack([np.zeros(n), params[:, P.TLY], np.zeros(n)], axis=-1)

    def carried(name: str) -> np.ndarray:
        rest = np.asarray(_REST_POS[name])
        shift = _jaw_rotate(rest, jaw, _JAW_PROTRUSION * pro)
        return rest + _JAW_COUPLING.get(name, 0.0) * shift + lateral

    pos: dict[str, np.ndarray] = {}
    gaps: list[np.ndarray] = []
    needed = set(names) | {"TT", "TD", "UL", "LL"}
    for name in needed:
        if name in RIGID:
            pos[name] = np.broadcast_to(np.asarray(_REST_POS[name]), (n, 3))
            continue
        p = carried(name)
        if name == "TD":
            p = p + td
        elif name == "TT":
            p = p + tt
        elif name in ("TB", "BR", "BL"):
            p = p + 0.55 * td + 0.45 * tt
            side = {"TB": 0.0, "BL": 1.0, "BR": -1.0}[name]
            # Grooving (lat > 0, /s/) lifts the blade's edges and lowers its midline.
            lift = lat if side else -0.4 * lat
            p = p + np.stack([np.zeros(n), 0.2 * side * lat, lift], -1)
        elif name == "UL":
            p = p + np.stack([pro, -0.7 * params[:, P.TLY], params[:, P.ULZ]], axis=-1)
        elif name == "LL":
            p = p + np.stack([1.1 * pro, np.zeros(n), params[:, P.LLZ]], axis=-1)
        elif name in ("LC", "LCL"):
            side = 1.0 if name == "LCL" else -1.0
            p = p + np.stack([0.8 * pro - 0.5 * spr, side * 1.5 * spr, 0.3 * params[:, P.LLZ]], -1)
        pos[name] = p
    for name in _TONGUE:
        if name in pos:
            p = pos[name].copy()
            ceiling = palate_height(p[:, 0], p[:, 1]) - _CONTACT_CLEARANCE_MM
            if name in ("TT", "TD"):
                gaps.append(ceiling - p[:, 2])
            p[:, 2] = _softmin(p[:, 2], ceiling, 0.7)
            pos[name] = p
    ul, ll = pos["UL"], pos["LL"].copy()
    ll[:, 2] = _softmin(ll[:, 2], ul[:, 2] - _LIP_CONTACT_MM, 0.8)
    pos["LL"] = ll
    aperture = np.maximum(ul[:, 2] - ll[:, 2] - _LIP_CONTACT_MM, 0.0)
    constriction = np.minimum(aperture, np.maximum(np.minimum(*gaps), 0.0) * 2.0)

    positions = np.stack([pos[nm] for nm in names], axis=1) if names else np.zeros((n, 0, 3))
    orientation = _orientation(names, jaw, pos)
    return Geometry(positions, orientation, aperture, constriction)


def _orientation(names: tuple[str, ...] | list[str], jaw: np.ndarray, pos: dict) -> np.ndarray:
    """Unit coil axes (n, s, 3): tongue coils tilt with the tongue, jaw-borne ones with the jaw."""
    n = jaw.shape[0]
    out = np.empty((n, len(names), 3))
    tongue_tilt = np.arctan2(pos["TT"][:, 2] - pos["TD"][:, 2], pos["TT"][:, 0] - pos["TD"][:, 0])
    for i, name in enumerate(names):
        tilt = -np.radians(jaw) * _JAW_COUPLING.get(name, 0.0)
        if name in _TONGUE:
            tilt = tilt + tongue_tilt
        base = np.radians(_BASE_ELEVATION_DEG.get(name, 0.0))
        az = np.radians(_BASE_AZIMUTH_DEG.get(name, 0.0))
        el = base + tilt
        out[:, i, 0] = np.cos(el) * np.cos(az)
        out[:, i, 1] = np.cos(el) * np.sin(az)
        out[:, i, 2] = np.sin(el)
    return out


# Coil axes at rest: tongue coils lie along the tongue, lip coils point up,
# mastoid coils point backwards-outwards (as typically glued).
_BASE_AZIMUTH_DEG = {"LMA": 150.0, "RMA": -150.0, "LCL": 60.0, "LC": -60.0, "LJ": 30.0}
_BASE_AZIMUTH_DEG.update({"RJ": -30.0, "BPL": 20.0, "BPR": -20.0})
_BASE_ELEVATION_DEG = {"UL": 70.0, "LL": 70.0, "UI": 60.0, "LI": 60.0, "NAS": 30.0}


def check_layout_names(names: list[str], where: str = "layout") -> list[str]:
    """Canonical names of ``names``; UsageError for an unknown articulator/reference."""
    out = []
    for name in names:
        c = canonical_sensor(name)
        if c is None:
            raise UsageError(
                f"{where}: the simulator cannot place sensor {name!r} "
                f"(knows {', '.join(SENSOR_NAMES)} and their aliases, emacap.sensors.SENSORS)"
            )
        out.append(c)
    return out
