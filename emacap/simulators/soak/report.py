"""The soak's report: the session read back against what the device sent and the faults.

Frames are matched to the simulator's by content (every float32 arrives exactly),
so nothing depends on how the recorder numbered them after a restart. Per trial:

* frames the device made, sent and the session stored over the trial's span (its
  stored frames, and the outages within its begin .. end + post-roll), each lost
  frame tied to an outage (a disconnect, the restart, the SIGKILL), a frame the
  simulator dropped, wire corruption, or a counted queue drop, or ``unexplained``;
* its status against the outages within it. The recorder measures a hole between
  two of its frames in device frames, but an outage at a trial's edge (the device
  away when it began or ended) and the restart's pause by the wall clock, which
  runs ``speed`` times slower than the device here: the expected status is what
  the recorder is to make of that measure against ``max_gap_s``, either status
  within ``_TOLERANCE_S`` of it;
* sync error against ``GroundTruth.audio_position`` mapped to stored-audio
  samples (the clock model's numbering: sample 0 is the trial's first stored
  sample, and a lost block is not in it);
* head-correction error against the ground truth head frame; QA flags against the
  injected dropouts and the loose reference.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ...model import ChannelRole
from ..config import SimConfig
from ..engine import EmaSimulator
from .plan import SoakPlan
from .run import RunRecord

__all__ = ["TrialCheck", "SoakReport", "analyze"]

#: An outage measure this close to ``max_gap_s`` (s) may give either status: the
#: harness's outage spans and the recorder's clock differ by latency and scheduling.
_TOLERANCE_S = 0.1


@dataclass
class TrialCheck:
    """One trial of the session against what was injected during it."""

    id: int
    prompt: str | None
    status: str
    expected_status: str  #: ``ok``, ``interrupted``, or both (``ok|interrupted``)
    faults: list[str]
    frames_made: int  #: device frames of the trial's span (the simulator's dropped ones too)
    frames_sent: int
    frames_stored: int
    lost: dict[str, int] = field(
        default_factory=dict
    )  #: lost frames by the fault that explains them
    outage_s: float = 0.0  #: the longest outage within the trial, as the recorder measures it
    sync_method: str | None = None
    sync_max_error_samples: float | None = None
    head_error_mm: float | None = None
    qa_flags: list[str] = field(default_factory=list)
    loose_inside: bool = False  #: the reference came loose well inside the trial's frames
    loose_near: bool = False  #: … or near enough that a flag is not wrong
    qa_due: list[str] = field(default_factory=list)  #: what QA is to flag, besides ``loose``


@dataclass
class SoakReport:
    plan: dict[str, Any]
    wall_s: float
    cpu_s: float
    trials: list[TrialCheck]
    second_recorder: dict[str, Any]
    kill: dict[str, Any]
    recorders: list[dict[str, Any]]
    memory_mb: list[tuple[float, float]]
    qa_recall: float
    qa_precision: float
    problems: list[str]
    #: how late the first trial began (s; the loose reference and clock jump are placed
    #: by when it was to begin)
    first_trial_late_s: float | None = None
    device_s: float = 0.0  #: the device time the run covered, s

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def summary(self) -> str:
        made = sum(t.frames_made for t in self.trials)
        sent = sum(t.frames_sent for t in self.trials)
        stored = sum(t.frames_stored for t in self.trials)
        lost: dict[str, int] = {}
        for t in self.trials:
            for k, v in t.lost.items():
                lost[k] = lost.get(k, 0) + v
        sync = [
            t.sync_max_error_samples
            for t in self.trials
            if t.sync_method == "pulses" and t.sync_max_error_samples is not None
        ]
        head = [t.head_error_mm for t in self.trials if t.head_error_mm is not None]
        mem = [m for _, m in self.memory_mb]
        lines = [
            f"soak: {len(self.trials)} trials, {self.device_s / 60:.1f} min of session in "
            f"{self.wall_s:.0f} s wall, "
            f"{self.cpu_s:.0f} s CPU (speed {self.plan['speed']:g}x); frames made {made}, "
            f"sent {sent}, stored {stored}; lost "
            + (", ".join(f"{k} {v}" for k, v in sorted(lost.items())) or "none"),
            f"  sync max error, {len(sync)} pulses trials: {max(sync):.4f} samples"
            if sync
            else "  sync: no trial synchronized by pulses",
            f"  head correction error: max {max(head):.3f} mm over {len(head)} trials"
            if head
            else "",
            f"  QA flags: recall {self.qa_recall:.2f}, precision {self.qa_precision:.2f} "
            f"(first trial {self.first_trial_late_s or 0:.2f} s late for its faults)",
            f"  recorder memory: {min(mem):.0f}..{max(mem):.0f} MB over {len(mem)} samples"
            if mem
            else "  recorder memory: not sampled",
            f"  second recorder (trial {self.second_recorder.get('during_trial')}): exit "
            f"{self.second_recorder.get('returncode')}: {self.second_recorder.get('stderr')}",
            f"  SIGKILL: {self.kill}",
        ]
        lines += [
            f"  trial {t.id} ({t.prompt}): {t.status} (expected {t.expected_status}; "
            f"outage {t.outage_s:.2f} s); faults {', '.join(t.faults) or 'none'}; "
            f"lost {t.lost or 0}; sync {t.sync_method} "
            f"{'' if t.sync_max_error_samples is None else f'{t.sync_max_error_samples:.3g}'}"
            f"; QA {','.join(t.qa_flags) or '-'}"
            for t in self.trials
        ]
        lines += [f"  PROBLEM: {p}" for p in self.problems]
        return "\n".join(x for x in lines if x)


@dataclass
class _Context:
    plan: SoakPlan
    cfg: SimConfig
    run: RunRecord
    ref: Any  # the simulator's frames, as the device made them
    truth: Any
    keys: dict[int, int]
    outages: list[tuple[str, int, int]]
    windows: dict[int, tuple[float, float | None]]  # trial id: (begin, end) monotonic s

    def seq_at(self, t_s: float) -> float:
        return (t_s - self.run.t0_ns / 1e9) * self.plan.speed * self.cfg.rate_hz

    def wall_of(self, seq: float) -> float:
        return self.run.t0_ns / 1e9 + seq / self.cfg.rate_hz / self.plan.speed


def analyze(plan: SoakPlan, cfg: SimConfig, session_dir: Path, run: RunRecord,
            events: list[dict[str, Any]], memlog: Path, given: int) -> SoakReport:  # fmt: skip
    """The report of a run (:func:`~emacap.simulators.soak.run.run_soak`)."""
    truth_sim = EmaSimulator(cfg.replace(keep_truth=True))
    ref = truth_sim.next_frames(given)
    made = int(ref.seq[-1]) + 1 if len(ref) else 0
    ctx = _Context(
        plan,
        cfg,
        run,
        ref,
        truth_sim.truth,
        {_key(ref.positions[i]): i for i in range(len(ref))},
        _outages(run, made, cfg.rate_hz * plan.speed),
        _windows(events),
    )
    manifest = json.loads((session_dir / "session.json").read_text("utf-8"))
    problems: list[str] = []
    checks = [
        c
        for t in manifest["trials"]
        if (c := _check_trial(ctx, session_dir, t, problems)) is not None
    ]
    recall, precision = _qa_scores(checks)
    for c in checks:
        if c.loose_inside and "loose" not in c.qa_flags:
            problems.append(
                f"trial {c.id}: the reference that came loose inside it is not flagged by QA"
            )
    problems += _process_problems(run, manifest)
    memory = _memory(memlog)
    if len(memory) >= 8:
        m = np.array([v for _, v in memory])
        q = len(m) // 4
        growth = float(np.median(m[-q:]) - np.median(m[q : 2 * q]))
        if growth > 50:
            problems.append(f"recorder memory grew {growth:.0f} MB over the run")
    first = min(ctx.windows.items(), default=None)
    late = None if first is None else first[1][0] - run.start_at_ns / 1e9
    return SoakReport(
        asdict(plan),
        run.wall_s,
        run.cpu_s,
        checks,
        run.second_recorder,
        run.kill,
        run.recorders,
        memory,
        recall,
        precision,
        problems,
        late,
        made / cfg.rate_hz,
    )


def _outages(run: RunRecord, made: int, per_wall_s: float) -> list[tuple[str, int, int]]:
    """The simulator seq spans no connection streamed, each named by the mark it meets
    (``restart``, ``SIGKILL``; else ``disconnect``)."""
    out = []
    prev = -1
    slack = round(0.2 * per_wall_s)
    for first, last in sorted(run.served) + [(made, made)]:
        if first > prev + 1:
            a, b = prev + 1, first - 1
            name = next(
                (n for n, x, y in run.marks if x - slack <= b and y + slack >= a), "disconnect"
            )
            out.append((name, a, b))
        prev = max(prev, last)
    return out


def _windows(events: list[dict[str, Any]]) -> dict[int, tuple[float, float | None]]:
    out: dict[int, tuple[float, float | None]] = {}
    for e in events:
        if e.get("trial") is None:
            continue
        if e["event"] == "begin":
            out[e["trial"]] = (e["t_ns"] / 1e9, None)
        elif e["event"] == "end" and e["trial"] in out:
            out[e["trial"]] = (out[e["trial"]][0], e["t_ns"] / 1e9)
    return out


def _check_trial(ctx: _Context, session_dir: Path, t: dict[str, Any],
                 problems: list[str]) -> TrialCheck | None:  # fmt: skip
    from ...acquisition.storage import read_trial_file

    h5 = session_dir / "trials" / f"{t['name']}.h5"
    if not h5.is_file():
        problems.append(f"trial {t['id']}: no trial file ({t['status']})")
        return None
    if t["status"] == "recording":
        problems.append(f"trial {t['id']}: left recording")
    try:
        data = read_trial_file(h5, salvage=True)
    except Exception as e:  # noqa: BLE001 - a trial the session cannot read is a finding
        problems.append(f"trial {t['id']} ({t['status']}): cannot be read: {type(e).__name__}: {e}")
        return None
    fb = data.frames
    valid = ~np.isnan(fb.positions).all(axis=(1, 2))
    idx = np.full(len(fb), -1)
    idx[valid] = [ctx.keys.get(_key(fb.positions[i]), -1) for i in np.flatnonzero(valid)]
    unknown = int((valid & (idx < 0)).sum())
    if unknown:
        problems.append(f"trial {t['id']}: {unknown} stored frames the device never sent")
    matched = idx >= 0
    if not matched.any():
        problems.append(f"trial {t['id']}: no frame of the device stored")
        return None
    src = ctx.ref.seq[idx[matched]]
    check = _frames_and_status(ctx, t, src)
    if check.expected_status.split("|").count(t["status"]) == 0:
        problems.append(
            f"trial {t['id']}: status {t['status']}, expected {check.expected_status} "
            f"(outage {check.outage_s:.2f} s) for faults "
            f"{', '.join(check.faults) or 'none'}; notes {t.get('notes')}"
        )
    if "unexplained" in check.lost:
        problems.append(
            f"trial {t['id']}: {check.lost['unexplained']} frames lost that no fault explains"
        )
    _sync(ctx, t, data, idx, matched, check, problems)
    check.head_error_mm = _head_error(data, ctx.truth, idx, matched)
    qa = t.get("qa") or {}
    check.qa_flags = sorted({_qa_kind(i) for i in qa.get("issues", [])} |
                            ({"loose"} if qa.get("loose_sensor") else set()))  # fmt: skip
    return check


def _frames_and_status(ctx: _Context, t: dict[str, Any], src: np.ndarray) -> TrialCheck:
    """Frames made, sent, stored and lost over the trial's span; the status it is due."""
    plan, rate = ctx.plan, ctx.cfg.rate_hz
    lo, hi = int(src.min()), int(src.max())
    begin, end = ctx.windows.get(t["id"], (None, None))
    post = round(plan.postroll_s * rate)
    w_lo = lo if begin is None else min(lo, int(ctx.seq_at(begin)))
    w_hi = hi if end is None else max(hi, int(ctx.seq_at(end)) + post)
    killed = ctx.run.kill.get("trial") == t["id"]
    if killed:  # its end is the SIGKILL
        w_hi = max(hi, int(ctx.run.kill["seq"]))
    inside = [(n, a, b) for n, a, b in ctx.outages if a <= w_hi and b >= w_lo]
    # the trial's span: its stored frames, and the outages of its window beyond them
    # (not the frames between: the recorder ends a trial where its writer has got to,
    # a little behind the device)
    ref_seq = ctx.ref.seq
    mine = (ref_seq >= lo) & (ref_seq <= hi)
    for _, a, b in inside:
        mine |= (ref_seq >= max(a, w_lo)) & (ref_seq <= min(b, w_hi))
    in_span = ref_seq[mine]
    stored = set(src.tolist())
    lost: dict[str, int] = {}
    dropped = (hi - lo + 1) - int(((ref_seq >= lo) & (ref_seq <= hi)).sum())
    if dropped:
        lost["dropped frame (device)"] = dropped
    missing = np.array([s for s in in_span.tolist() if s not in stored], np.int64)
    sent = len(in_span)
    for name, a, b in inside:
        n = int(((missing >= a) & (missing <= b)).sum())
        sent -= n
        if n:
            lost[name] = lost.get(name, 0) + n
    rest = [s for s in missing.tolist() if not any(a <= s <= b for _, a, b in inside)]
    for why in _why_rest(ctx, t, rest):
        lost[why] = lost.get(why, 0) + 1
    faults = [f"{n}:{a}..{b}" for n, a, b in inside]
    faults += _fault_events(ctx, lo, hi)
    expected, outage_s = (
        ("recovered|interrupted", 0.0) if killed else _expected(ctx, src, inside, begin, end)
    )
    check = TrialCheck(
        t["id"],
        (t.get("prompt") or {}).get("prompt_id"),
        t["status"],
        expected,
        faults,
        len(in_span) + dropped,
        sent,
        len(src),
        lost,
        outage_s,
    )
    loose = ctx.cfg.faults.loose_sensor
    if loose is not None:  # with frames on both sides for the reference distances to change
        at = loose.at_s * rate
        check.loose_inside = lo + 0.5 * rate <= at <= hi - 0.5 * rate
        check.loose_near = lo - 0.5 * rate <= at <= hi + 0.5 * rate
    check.qa_due = _qa_due(ctx, src, inside, len(in_span) + dropped)
    return check


def _qa_due(
    ctx: _Context, src: np.ndarray, inside: list[tuple[str, int, int]], span: int
) -> list[str]:
    """What QA is to flag in the trial: the loose reference inside it (``loose``); a
    sensor's dropout, or a hole of the device's between two of its frames, over
    ``QaSettings.dropout_max_pct`` of its frames (``missing``)."""
    from ...calibration.qa import QaSettings

    limit = QaSettings().dropout_max_pct / 100 * span
    due = []
    holes = [b - a + 1 for _, a, b in inside if (src < a).any() and (src > b).any()]
    drops = [
        int(e.details.get("frames", 0))
        for e in ctx.truth.events
        if e.kind == "dropout" and src.min() <= e.seq <= src.max()
    ]
    if max(holes + drops, default=0) > limit:
        due.append("missing")
    return due


def _why_rest(ctx: _Context, t: dict[str, Any], missing: list[int]) -> list[str]:
    """Why each frame the device sent is not stored, outages aside: a run of a few is the
    wire's corruption, the SIGKILL's last unflushed writes, or a counted queue drop."""
    out = []
    runs: list[list[int]] = []
    for s in missing:
        if runs and s - runs[-1][-1] <= 2:
            runs[-1].append(s)
        else:
            runs.append([s])
    counted = sum((t.get("counts") or {}).get("dropped", {}).values())
    kill = ctx.run.kill.get("seq")
    for r in runs:
        if (
            kill is not None
            and ctx.run.kill.get("trial") == t["id"]
            and r[-1] >= kill - round(ctx.cfg.rate_hz * ctx.plan.speed)
        ):
            why = "SIGKILL"
        elif ctx.cfg.faults.corrupt_byte_rate and len(r) <= 8:
            why = "wire corruption"
        elif counted:
            why = "queue drop (counted)"
        else:
            why = "unexplained"
        out += [why] * len(r)
    return out


def _expected(ctx: _Context, src: np.ndarray, inside: list[tuple[str, int, int]],
              begin: float | None, end: float | None) -> tuple[str, float]:  # fmt: skip
    """The status due to the trial and the longest outage as the recorder measures it (s).

    A hole between two of the trial's frames is measured in device frames (the
    restart's by host time, wall seconds); one at the trial's end by the wall time
    from the device's last frame to ``end()`` plus the post-roll; one at its start
    by the wall time from ``begin()`` to the first frame.
    """
    plan, rate = ctx.plan, ctx.cfg.rate_hz
    longest = 0.0
    for name, a, b in inside:
        before, after = bool((src < a).any()), bool((src > b).any())
        if before and after:
            frames = (b - a + 1) / rate
            m = frames / plan.speed if name == "restart" else frames
        elif before and end is not None:
            t_a = ctx.wall_of(a)
            m = (
                end - t_a + plan.postroll_s
                if t_a < end
                else (ctx.seq_at(end) + plan.postroll_s * rate - a) / rate
            )
        elif after and begin is not None:
            m = ctx.wall_of(b + 1) - begin
        else:
            m = 0.0
        longest = max(longest, m)
    if longest > plan.max_gap_s + _TOLERANCE_S:
        return "interrupted", longest
    if longest < plan.max_gap_s - _TOLERANCE_S:
        return "ok", longest
    return "ok|interrupted", longest


def _fault_events(ctx: _Context, lo: int, hi: int) -> list[str]:
    out = []
    for e in ctx.truth.events:
        d = e.to_dict()
        seq = int(d.get("seq", -1))
        if lo <= seq <= hi and d.get("kind") != "dropped_frame":
            kind = str(d.get("kind", "fault"))
            out.append(f"{'loose' if 'loose' in kind else kind}:{seq}")
    return out


def _sync(ctx: _Context, t: dict[str, Any], data: Any, idx: np.ndarray, matched: np.ndarray,
          check: TrialCheck, problems: list[str]) -> None:  # fmt: skip
    """Max sync error against the truth, in stored-audio samples."""
    from ...clock_model import ClockModel

    sync = t.get("sync") or {}
    check.sync_method = (sync.get("quality") or {}).get("method")
    if not sync.get("model") or not data.audio_blocks:
        return
    model = ClockModel.from_dict(sync["model"])
    pos = np.asarray(model.position(data.frames.seq[matched]), np.float64)
    want = _stored_position(data.audio_blocks, ctx.truth.audio_position[idx[matched]])
    ok = np.isfinite(want)
    if not ok.any():
        return
    check.sync_max_error_samples = float(np.max(np.abs(pos[ok] - want[ok])))
    bound = ctx.plan.max_sync_error_samples
    if check.sync_method == "pulses" and check.sync_max_error_samples > bound:
        problems.append(
            f"trial {t['id']}: sync error {check.sync_max_error_samples:.3f} samples "
            f"> {bound} (flagged pulses)"
        )


def _stored_position(blocks: list[Any], sim_pos: np.ndarray) -> np.ndarray:
    """Simulator audio positions as positions in the stored audio (its sample 0 is the
    trial's first stored sample; a block lost to an overflow is not there): NaN where
    the sample was not stored."""
    first = np.array([b.first_sample for b in blocks], np.float64)
    n = np.array([len(b.samples) for b in blocks], np.float64)
    at = np.concatenate([[0.0], np.cumsum(n)[:-1]])
    k = np.clip(np.searchsorted(first, sim_pos, side="right") - 1, 0, len(blocks) - 1)
    into = sim_pos - first[k]
    return np.where((into >= 0) & (into < n[k]), at[k] + into, np.nan)


def _process_problems(run: RunRecord, manifest: dict[str, Any]) -> list[str]:
    """The second recorder, the SIGKILL and resume, and any recorder's bug."""
    out = []
    two = run.second_recorder
    trials = {t["id"]: t for t in manifest["trials"]}
    if not two or two.get("returncode") in (0, None):
        out.append(f"second recorder: was not refused ({two})")
    elif len(two.get("stderr", "").splitlines()) != 1 or two.get("returncode") == 3:
        out.append(f"second recorder: refusal not one line: {two.get('stderr')!r}")
    elif not two.get("trial_open"):
        out.append(f"second recorder: trial {two.get('during_trial')} ended before it was refused")
    during = trials.get(two.get("during_trial"))
    if during is not None and during["status"] == "recovered":
        out.append(f"second recorder: recovered trial {during['id']} of the first one")
    for r in run.recorders:
        if r["returncode"] not in (0, -9):
            out.append(f"recorder {r['pid']}: exit {r['returncode']}: {r['stderr']}")
    if not any(name == "restart" for name, _, _ in run.marks):
        out.append("restart: the device was not restarted (the recorder ended first)")
    kill = run.kill
    if "trial" not in kill:
        out.append(f"SIGKILL: {kill.get('error', 'not done')}")
        return out
    if not kill.get("open"):
        out.append(f"SIGKILL: trial {kill['trial']} had ended when it landed")
    cut = trials.get(kill["trial"])
    if cut is None or cut["status"] not in ("recovered", "interrupted"):
        out.append(f"SIGKILL: trial {kill['trial']} is {cut and cut['status']}, not recovered")
    elif cut.get("error"):
        out.append(f"SIGKILL: the cut trial {kill['trial']} was not recovered: {cut['error']}")
    again = [t for t in manifest["trials"] if t["id"] > kill["trial"] and
             (t.get("prompt") or {}).get("prompt_id") == kill.get("prompt")]  # fmt: skip
    if not again:
        out.append(
            f"SIGKILL: prompt {kill.get('prompt')} of the cut trial {kill['trial']} was "
            "not offered again on resume"
        )
    return out


def _qa_scores(checks: list[TrialCheck]) -> tuple[float, float]:
    """QA recall and precision over what it is to flag (:func:`_qa_due`, the loose
    reference); a trial cut by the SIGKILL (frames missing by design) is left out, and
    a loose flag on a trial that holds the step near its edge is neither."""
    tp = fp = fn = 0
    for c in checks:
        if c.status == "recovered":
            continue
        due = set(c.qa_due) | ({"loose"} if c.loose_inside else set())
        flags = set(c.qa_flags) & {"loose", "missing"}
        edge = {"loose"} if c.loose_near else set()
        tp += len(due & flags)
        fn += len(due - flags)
        fp += len(flags - due - edge)
    return (tp / (tp + fn) if tp + fn else 1.0), (tp / (tp + fp) if tp + fp else 1.0)


def _key(p: np.ndarray) -> int:
    return hash(np.ascontiguousarray(p, np.float32).tobytes())


def _qa_kind(issue: Any) -> str:
    text = json.dumps(issue).lower()
    if "loose" in text or "rigid" in text:
        return "loose"
    if "missing" in text or "lost" in text or "dropout" in text:
        return "missing"
    return "other"


def _head_error(data: Any, truth: Any, idx: np.ndarray, matched: np.ndarray) -> float | None:
    """Max distance (mm) of the head-corrected articulators from the truth, after taking
    out the one rigid transform between the two head frames (a trial's own reference)."""
    try:
        from ...calibration.session import calibrate_session
        from ...model import Recording

        rec = Recording(
            layout=data.layout, frames=data.frames, rate_hz=data.rate_hz, info=data.info
        )
        # the trial is its own calibration (as emacap.api.head_correct without a session's)
        hc = calibrate_session(rec, list(rec.layout.references), duration_s=1.0).correct(rec)
    except Exception:  # noqa: BLE001 - a trial too short or broken to calibrate: no figure
        return None
    got = hc.frames.positions[matched].astype(np.float64)
    want = truth.positions_head[idx[matched]].astype(np.float64)
    arts = [i for i, c in enumerate(data.layout) if c.role is ChannelRole.ARTICULATOR]
    g, w = got[:, arts].reshape(-1, 3), want[:, arts].reshape(-1, 3)
    ok = np.isfinite(g).all(axis=1) & np.isfinite(w).all(axis=1)
    if ok.sum() < 10:
        return None
    w, g = w[ok], g[ok]
    wc, gc = w.mean(axis=0), g.mean(axis=0)
    u, _, vt = np.linalg.svd((w - wc).T @ (g - gc))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return float(np.max(np.linalg.norm((w - wc) @ r.T + gc - g, axis=1)))


def _memory(path: Path) -> list[tuple[float, float]]:
    if not path.is_file():
        return []
    rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    return [(float(r[0]), float(r[1])) for r in rows if len(r) == 2]  # a SIGKILL cuts a line
