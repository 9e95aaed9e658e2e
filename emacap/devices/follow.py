"""A ``.pos`` file that another program is still writing, read as a live device.

``follow://PATH?poll=0.02&open_timeout=10&start=begin&idle_end=5``

This is how a lab with a real AG501 gets a live stream: Carstens' recorder
writes ``NNNN.pos`` to a local disk or a network share, and emacap follows it.
``PATH`` is everything between ``follow://`` and ``?`` (``follow:///abs/0001.pos``,
``follow://rel/0001.pos``), either

* a file, ``follow://trials/0003.pos``: that file, which may not exist yet
  (its folder must); or
* a folder, ``follow://trials``: the highest-numbered ``NNNN.pos`` in it (the
  trial being recorded), and then each next one as it appears. Only names made
  of digits and ``.pos`` (any case) count; "next" is the lowest number above the
  current file's. The folder is listed while the current file has nothing new,
  at most every 0.25 s.

Options (keyword arguments win over URL query options; any other is refused,
naming it):

``poll``
    seconds between looks at the file while it has no new sample (default
    0.02). Delivery latency is about half of it on average, at most all of it.
``open_timeout``
    seconds :meth:`~emacap.devices.base.Device.open` waits for the file (in a
    folder: for a ``NNNN.pos``) to appear and for its whole header (default 10;
    0 = it must be there). A recorder creates the file before it writes the
    header, so an empty file or a partial header means "wait", not "broken".
``start``
    ``begin`` (default): deliver the first file from sample 0; ``end``: skip
    the samples it holds at open, as ``tail -f`` does. Later files of a folder
    are new and always start at sample 0.
``idle_end``
    seconds without a new sample (and, in a folder, without a next file) after
    which the stream ends (:attr:`~emacap.devices.base.Device.ended`, iteration
    stops): the recorder has stopped. Default: follow until closed.

Blocks: ``seq`` is the sample index in the file (0 = its first sample),
``device_time_ns`` = ``seq / rate`` (the file's clock; the AG501 writes no
times), ``host_time_ns`` the moment the sample was read (the base class's stamp),
positions (mm, device frame), angles (degrees), rms and the seventh value as
the file holds them, bit for bit. Only whole samples are delivered: the bytes
of a sample still being written stay in the file until the rest arrives. Each
block holds the samples of one file, at most one second's worth.

**A new file.** When a folder's next ``NNNN.pos`` has appeared and its header is
complete, what the current file holds is read to its last whole sample (a
partial sample left at its end is logged and counted in
``stats.bytes_skipped``), and the stream moves on. The next block is the first
of the new file: its ``seq`` restarts at 0, its first frame carries
``CLOCK_JUMP | GAP_BEFORE`` (so a sync model splits there), and
:attr:`FollowDevice.path`, ``info.serial``, ``info.sensor_names``,
:attr:`FollowDevice.header` and :attr:`FollowDevice.layout` describe the new
file; :attr:`FollowDevice.files_started` counts the files. The next file must
have the stream's channel count and rate, else :class:`~emacap.errors.DeviceError`.

**A file that changes under the follower** raises :class:`FileChangedError` (a
``DeviceError`` and a ``FormatError``, naming the file and a byte offset),
never a shifted stream: it shrank below what was seen (offset = its new size),
another file took its name (a new inode; offset = how far the old one was
read), or it was removed. A file truncated and rewritten to at least its old
size between two polls cannot be told from one that grew.

The header is parsed by :func:`emacap.formats.pos.read_pos_header`, and every
block's positions get the check :func:`emacap.formats.pos.read_pos` applies
(:func:`emacap.formats._describe.first_implausible`). A live stream is not
stopped for one bad sample: a sensor's sample that no articulograph produces
(a coordinate beyond ±2000 mm or infinite, or partly NaN) is delivered as not
tracked (its positions, angles and rms NaN, the seventh value kept), counted
in ``stats.implausible`` (:class:`FollowStats`), and logged as a warning
naming the file and the byte of the first in each file (later ones of that
file are counted, and their number logged when the file is left or closed).
A file on disk that is read whole (``emacap info``, ``convert``) is still
refused at its byte by ``read_pos``.
"""

from __future__ import annotations

import io
import logging
import math
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import (
    DeviceError,
    DeviceNotAvailableError,
    DeviceTimeoutError,
    FormatError,
    UsageError,
)
from ..formats._describe import MAX_ABS_MM, first_implausible
from ..formats.pos import (
    FIXED_LEN,
    MAGIC,
    MAGIC_LEN,
    POS_VALUES,
    PosHeader,
    probe,
    read_pos_header,
    value_offset,
)
from ..model import FrameBlock, FrameFlag, SensorLayout
from ..recording_info import RecordingInfo
from .base import Device, DeviceStats
from .url import parse_device_url

__all__ = ["FollowDevice", "FollowStats", "FileChangedError", "OPTIONS", "trial_number"]

log = logging.getLogger(__name__)

#: The options a ``follow://`` URL (or keyword argument) may set.
OPTIONS = ("poll", "open_timeout", "start", "idle_end")
_STARTS = ("begin", "end")
_TRIAL_NAME = re.compile(r"([0-9]+)\.pos", re.IGNORECASE)
_MAX_BLOCK_S = 1.0  # a backlog (start=begin on a long file) comes in bounded blocks
_LIST_EVERY_S = 0.25  # a folder on a network share can take milliseconds to list
_NEW_FILE = np.uint16(FrameFlag.CLOCK_JUMP | FrameFlag.GAP_BEFORE)


@dataclass
class FollowStats(DeviceStats):
    """:class:`~emacap.devices.base.DeviceStats` plus ``implausible``: the sensor samples
    delivered as NaN (not tracked) because the file held values no articulograph produces."""

    implausible: int = 0


class FileChangedError(DeviceError, FormatError):
    """The followed file shrank, was replaced or removed: its stream cannot go on unshifted.

    A :class:`~emacap.errors.DeviceError` (the live stream is lost) that, as a
    :class:`~emacap.errors.FormatError`, names the file and the byte offset.
    """


def trial_number(path: str | os.PathLike[str]) -> int | None:
    """The number of a trial file named ``NNNN.pos`` (digits only), else None."""
    m = _TRIAL_NAME.fullmatch(Path(path).name)
    return int(m.group(1)) if m else None


def _header_pending(head: bytes, size: int) -> bool:
    """True while the file is the beginning of a V002/V003 header and not yet all of it."""
    if len(head) < FIXED_LEN:
        return MAGIC.startswith(head) or head.startswith(MAGIC)
    size_text = head[MAGIC_LEN : FIXED_LEN - 1]
    return head.startswith(MAGIC) and size_text.isdigit() and size < int(size_text)


@dataclass(eq=False)
class _Followed:
    """One open file: its header and how far it has been delivered."""

    path: Path
    file: io.FileIO
    identity: tuple[int, int]  # (st_dev, st_ino): another file under the same name differs
    header: PosHeader
    layout: SensorLayout | None
    info: RecordingInfo
    next_sample: int = 0
    size_seen: int = 0
    new_file: bool = False  # flag the first frame delivered from it
    implausible: int = 0  # sensor samples of this file delivered as NaN

    @property
    def sample_bytes(self) -> int:
        return self.header.n_channels * POS_VALUES * 4

    @property
    def read_end(self) -> int:
        """Byte offset just past the last sample delivered."""
        return self.header.header_size + self.next_sample * self.sample_bytes

    def whole_samples(self, size: int) -> int:
        return max(0, size - self.header.header_size) // self.sample_bytes


class FollowDevice(Device):
    """Follows a ``.pos`` file (or a folder's ``NNNN.pos`` files) as it is written.

    See the module docstring for the URL, the options and what blocks carry.

    Attributes
    ----------
    path : Path or None
        The file followed now (None before :meth:`open`).
    header : PosHeader or None
        Its header.
    layout : SensorLayout or None
        The layout its V003 header describes, else None.
    recording_info : RecordingInfo or None
        What its header says the data means (frame, provenance; default otherwise).
    files_started : int
        Files followed so far, the current one included.
    """

    URL_OPTIONS = OPTIONS

    def __init__(self, url: str, **options: Any) -> None:
        super().__init__(url, **options)
        self.stats: FollowStats = FollowStats()
        parsed = parse_device_url(url)
        unknown = sorted((set(parsed.query) | set(options)) - set(OPTIONS))
        if unknown:
            raise UsageError(f"{url}: unknown option {unknown[0]!r} (known: {', '.join(OPTIONS)})")
        if not parsed.location:
            raise UsageError(f"{url}: no file or folder (expected follow://path/to/0001.pos "
                             "or follow://path/to/session)")
        self.target = Path(parsed.location)
        self.poll_s = float(self._option("poll", 0.02, float))
        self.open_timeout_s = float(self._option("open_timeout", 10.0, float))
        self.start = str(self._option("start", "begin", str)).lower()
        idle = self._option("idle_end", None, float)
        if not (math.isfinite(self.poll_s) and self.poll_s > 0):
            raise UsageError(f"{url}: option poll={self.poll_s:g} must be > 0 s")
        if not (math.isfinite(self.open_timeout_s) and self.open_timeout_s >= 0):
            raise UsageError(f"{url}: option open_timeout={self.open_timeout_s:g} must be >= 0 s")
        if self.start not in _STARTS:
            raise UsageError(f"{url}: option start={self.start!r} must be begin or end")
        if idle is not None and not (math.isfinite(idle) and idle > 0):
            raise UsageError(f"{url}: option idle_end={idle:g} must be > 0 s")
        self.idle_end_s: float | None = idle
        self.files_started = 0
        self._cur: _Followed | None = None
        self._folder = False
        self._last_data = 0.0
        self._listed_at = -math.inf

    # --- what is followed now ----------------------------------------------
    @property
    def path(self) -> Path | None:
        return None if self._cur is None else self._cur.path

    @property
    def header(self) -> PosHeader | None:
        return None if self._cur is None else self._cur.header

    @property
    def layout(self) -> SensorLayout | None:
        return None if self._cur is None else self._cur.layout

    @property
    def recording_info(self) -> RecordingInfo | None:
        return None if self._cur is None else self._cur.info

    # --- Device --------------------------------------------------------------
    def _open(self) -> None:
        self._folder = self.target.is_dir()
        if not self._folder and self.target.suffix.lower() != ".pos":
            raise DeviceNotAvailableError(f"{self.url}: {self.target} is neither a folder nor a "
                                          ".pos file")
        where = self.target if self._folder else self.target.parent
        if not where.is_dir():
            raise DeviceNotAvailableError(f"{self.url}: no such folder {where}")
        deadline = time.monotonic() + self.open_timeout_s
        while True:
            path = self._newest() if self._folder else self.target
            opened = None if path is None else self._try_open(path)
            if opened is not None:
                break
            if time.monotonic() >= deadline:
                raise DeviceTimeoutError(self._not_ready(path))
            time.sleep(self.poll_s)
        if self.start == "end":
            opened.next_sample = opened.whole_samples(opened.size_seen)
        opened.new_file = False
        self._switch_to(opened)

    def _close(self) -> None:
        if self._cur is not None:
            self._log_implausible(self._cur)
            self._cur.file.close()
            self._cur = None

    def _read_internal(self, timeout: float | None) -> FrameBlock | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            block = self._poll()
            if block is not None or self._ended:
                return block
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                return None
            time.sleep(self.poll_s if deadline is None else min(self.poll_s, deadline - now))

    # --- one look at the file ------------------------------------------------
    def _poll(self) -> FrameBlock | None:
        cur = self._cur
        assert cur is not None
        block = self._read_samples(cur)
        if block is not None:
            return block
        now = time.monotonic()
        if self._folder and now - self._listed_at >= _LIST_EVERY_S:
            nxt = self._next_after(cur.path)
            if nxt is None:
                self._listed_at = now  # once a next file is there, it is looked at every poll
            else:
                # The recorder opens the next trial once it has closed this one, so what
                # this file holds now is all it will hold: read that first, then move on.
                block = self._read_samples(cur)
                if block is not None:
                    return block
                opened = self._try_open(nxt)
                if opened is not None:
                    self._finish(cur)
                    self._switch_to(opened)
                    return self._read_samples(opened)
        if self.idle_end_s is not None and now - self._last_data >= self.idle_end_s:
            log.info("%s: no new sample for %g s; the stream ends", self.url, self.idle_end_s)
            self._end_of_stream()
        return None

    def _read_samples(self, cur: _Followed) -> FrameBlock | None:
        """The whole samples written since the last read (at most a second's worth)."""
        size = self._checked_size(cur)
        n = min(cur.whole_samples(size) - cur.next_sample, self._max_block(cur))
        if n <= 0:
            return None
        ch = cur.header.n_channels
        arr = np.empty((n, ch, POS_VALUES), "<f4")
        buf = arr.reshape(-1).view(np.uint8).data
        cur.file.seek(cur.read_end)
        got = 0
        while got < len(buf):  # a network file system may return less than asked
            k = cur.file.readinto(buf[got:])
            if not k:
                break
            got += k
        n = got // cur.sample_bytes
        if n == 0:
            return None
        arr = arr[:n]
        self._untrack_implausible(cur, arr)
        first = cur.next_sample
        block = FrameBlock.from_pos_array(arr, rate_hz=cur.header.rate_hz, first_seq=first)
        if cur.new_file:
            block.flags[0] |= _NEW_FILE
            cur.new_file = False
        cur.next_sample += n
        self._last_data = time.monotonic()
        return block

    def _untrack_implausible(self, cur: _Followed, arr: np.ndarray) -> None:
        """Sensor samples of ``arr`` (n, ch, 7) no articulograph produces become NaN."""
        first = first_implausible(arr[:, :, :3])
        if first is None:
            return
        p = arr[:, :, :3]
        nan = np.isnan(p)
        with np.errstate(invalid="ignore"):
            bad = (nan.any(-1) & ~nan.all(-1)) | (~nan & ~(np.abs(p) <= MAX_ABS_MM)).any(-1)
        n = int(bad.sum())
        if cur.implausible == 0:
            f, c, a = first
            v = float(p[f, c, a])
            what = "a partly NaN position" if math.isnan(v) else f"{v:.6g} mm"
            log.warning("%s: byte %d: sample %d, channel %d, %s: %s is no articulograph's "
                        "value; that sensor's sample is delivered as NaN (not tracked), and "
                        "later ones of this file are counted", cur.path,
                        value_offset(cur.header, cur.next_sample + f, c, a),
                        cur.next_sample + f, c + 1, "xyz"[a], what)
        arr[bad, :6] = np.nan
        cur.implausible += n
        self.stats.implausible += n

    def _log_implausible(self, cur: _Followed) -> None:
        if cur.implausible > 1:
            log.warning("%s: %d implausible sensor sample(s) in all delivered as NaN",
                        cur.path, cur.implausible)

    def _checked_size(self, cur: _Followed) -> int:
        """The file's size now, after checking it is the same file and has not shrunk."""
        try:
            st = os.stat(cur.path)
        except FileNotFoundError:
            raise FileChangedError(f"removed while followed (read up to here: {cur.next_sample} "
                                   "samples delivered)", cur.path, cur.read_end) from None
        if (st.st_dev, st.st_ino) != cur.identity:
            raise FileChangedError(f"replaced by another file while followed (inode changed; "
                                   f"read up to here: {cur.next_sample} samples delivered)",
                                   cur.path, cur.read_end)
        size = st.st_size  # the same inode as the open file: its size
        if size < cur.size_seen:
            raise FileChangedError(f"shrank from {cur.size_seen} to {size} bytes while followed "
                                   f"({cur.next_sample} samples delivered); the stream would "
                                   "shift", cur.path, size)
        cur.size_seen = size
        return size

    def _max_block(self, cur: _Followed) -> int:
        return max(1, round(_MAX_BLOCK_S * cur.header.rate_hz))

    # --- files ---------------------------------------------------------------
    def _try_open(self, path: Path) -> _Followed | None:
        """``path`` opened with its header parsed, or None while it is absent or its
        header incomplete."""
        try:
            f = open(path, "rb", buffering=0)  # noqa: SIM115 - kept open while followed
        except FileNotFoundError:
            return None
        except OSError as e:
            raise DeviceNotAvailableError(f"{self.url}: cannot open {path}: {e.strerror}") \
                from None
        try:
            st = os.fstat(f.fileno())
            head, size = probe(path)
            if _header_pending(head, size):
                f.close()
                return None
            header, layout, info = read_pos_header(path, head, size)
        except BaseException:
            f.close()
            raise
        assert isinstance(f, io.FileIO)
        return _Followed(path, f, (st.st_dev, st.st_ino), header, layout, info,
                         size_seen=size, new_file=True)

    def _switch_to(self, new: _Followed) -> None:
        old = self._cur
        h = new.header
        if old is not None and (h.n_channels, h.rate_hz) != (old.header.n_channels,
                                                             old.header.rate_hz):
            new.file.close()
            raise DeviceError(
                f"{new.path}: {h.n_channels} channels at {h.rate_hz:g} Hz, but the stream "
                f"from {old.path} has {old.header.n_channels} at {old.header.rate_hz:g} Hz "
                "(a follow:// stream keeps one channel count and rate)")
        self._cur = new
        self.files_started += 1
        self._last_data = time.monotonic()
        names = (new.layout or SensorLayout.generic(h.n_channels)).names
        self._info.model = "follow"
        self._info.serial = str(new.path)
        self._info.n_channels = h.n_channels
        self._info.rate_hz = h.rate_hz
        self._info.sensor_names = list(names)
        self._info.protocol = f"AG50x .pos {h.version}"
        log.info("%s: following %s from sample %d", self.url, new.path, new.next_sample)

    def _finish(self, cur: _Followed) -> None:
        """Close a file the stream has moved past, counting a partial sample left at its end."""
        rest = cur.size_seen - cur.read_end
        if rest:
            log.warning("%s: ends with %d bytes of a partial sample, not delivered", cur.path,
                        rest)
            self.stats.bytes_skipped += rest
        self._log_implausible(cur)
        cur.file.close()

    def _trials(self) -> list[tuple[int, str]]:
        try:
            names = os.listdir(self.target)
        except OSError as e:
            raise DeviceError(f"{self.url}: cannot list {self.target}: {e.strerror}") from None
        return sorted((n, name) for name in names if (n := trial_number(name)) is not None)

    def _newest(self) -> Path | None:
        trials = self._trials()
        return self.target / trials[-1][1] if trials else None

    def _next_after(self, path: Path) -> Path | None:
        now = trial_number(path)
        assert now is not None
        later = [name for n, name in self._trials() if n > now]
        return self.target / later[0] if later else None

    def _not_ready(self, path: Path | None) -> str:
        wait = f"after open_timeout={self.open_timeout_s:g} s"
        if path is None:
            return f"{self.url}: no NNNN.pos in {self.target} {wait}"
        if not path.exists():
            return f"{self.url}: {path} does not exist {wait}"
        size = path.stat().st_size
        return f"{self.url}: {path}: header still incomplete {wait} (the file has {size} bytes)"
