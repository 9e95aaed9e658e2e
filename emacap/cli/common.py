"""Helpers shared by the subcommands: JSON output, progress bars, option parsing."""

from __future__ import annotations

import json
import re
import sys
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import Any, TypeVar

from ..errors import CalibrationError, UsageError
from ..formats.sidecar import to_jsonable

T = TypeVar("T")


class LazyChoices(Sequence[str]):
    """``argparse`` choices read from the library only when a command needs them.

    ``loader`` returns the choices; it runs the first time they are checked or
    shown, so registering a subcommand does not import its library (``emacap
    --help`` imported scipy for every command: 1.4 s). Give the argument a
    ``metavar`` and put ``%(choices)s`` in its help, or argparse lists the choices
    when the argument is added.
    """

    def __init__(self, loader: Callable[[], Sequence[str]]) -> None:
        self._loader = loader
        self._choices: Sequence[str] | None = None

    def _get(self) -> Sequence[str]:
        if self._choices is None:
            self._choices = tuple(self._loader())
        return self._choices

    def __getitem__(self, i: Any) -> Any:
        return self._get()[i]

    def __len__(self) -> int:
        return len(self._get())

    def __contains__(self, value: object) -> bool:
        return value in self._get()


#: What :func:`printable` escapes: C0 and C1 controls (ESC among them), DEL, and the
#: bidirectional overrides and isolates that reorder what a terminal shows.
_CONTROLS = re.compile("[\x00-\x1f\x7f-\x9f\u061c\u200e\u200f\u202a-\u202e\u2066-\u2069]")


def printable(text: object, *, keep_newlines: bool = False) -> str:
    """``text`` safe to print on a terminal: every control character shown as text.

    Data (a prompt, a sensor or file name, a note) never reaches the terminal
    raw, so it cannot move the cursor, clear the screen or set the window
    title: ESC becomes ``\\x1b``, a tab ``\\t``, a carriage return ``\\r``,
    other C0/C1 controls and DEL ``\\xNN``, bidi overrides ``\\u202e``. With
    ``keep_newlines``, ``\\n`` stays a line break (a message of several lines).
    """

    def esc(m: re.Match[str]) -> str:
        c = m.group()
        if c == "\n" and keep_newlines:
            return c
        named = {"\t": "\\t", "\n": "\\n", "\r": "\\r"}.get(c)
        return named or (f"\\x{ord(c):02x}" if ord(c) < 0x100 else f"\\u{ord(c):04x}")

    return _CONTROLS.sub(esc, str(text))


def print_json(obj: Any) -> None:
    json.dump(to_jsonable(obj), sys.stdout, indent=2)
    sys.stdout.write("\n")


def progress(
    iterable: Iterable[T], total: int | None = None, desc: str = "", enabled: bool = True
) -> Iterator[T]:
    """A tqdm progress bar on stderr, shown only when stderr is a terminal."""
    if not enabled or not sys.stderr.isatty():
        yield from iterable
        return
    from tqdm import tqdm

    yield from tqdm(iterable, total=total, desc=desc, unit="", leave=False, file=sys.stderr)


@contextmanager
def progress_amount(
    total: float, desc: str = "", unit: str = "", enabled: bool = True
) -> Iterator[Callable[[float], object]]:
    """A tqdm bar over an amount (e.g. seconds simulated), advanced by calling what
    it yields; shown only when stderr is a terminal, else the call does nothing."""
    if not enabled or not sys.stderr.isatty():
        yield lambda amount: None
        return
    from tqdm import tqdm

    with tqdm(total=total, desc=desc, unit=unit, leave=False, file=sys.stderr) as bar:
        yield bar.update


@contextmanager
def busy(desc: str, enabled: bool = True) -> Iterator[None]:
    """Elapsed time on a terminal's stderr while one long call runs (a write that
    cannot report its progress, e.g. compressing a MATLAB file); nothing elsewhere."""
    if not enabled or not sys.stderr.isatty():
        yield
        return
    import threading

    from tqdm import tqdm

    done = threading.Event()
    with tqdm(desc=desc, bar_format="{desc}: {elapsed}", leave=False, file=sys.stderr) as bar:

        def tick() -> None:
            while not done.wait(0.5):
                bar.refresh()

        ticker = threading.Thread(target=tick, daemon=True)
        ticker.start()
        try:
            yield
        finally:
            done.set()
            ticker.join()


@contextmanager
def warnings_as_lines(command: str) -> Iterator[None]:
    """Show Python warnings as ``emacap COMMAND: warning: ...`` lines on stderr.

    The default format adds the source file and line, which mean nothing to an
    operator (e.g. ``--lenient`` dropping a partial sample). ``main`` wraps
    every subcommand in it.
    """

    def show(message: Warning | str, category: type[Warning], *_: Any, **__: Any) -> None:
        print(f"emacap {command}: warning: {message}", file=sys.stderr)

    with warnings.catch_warnings():
        warnings.simplefilter("default")
        warnings.showwarning = show
        yield


def parse_channels(text: str, channels: int | Any, option: str) -> list[int]:
    """``"11,12,13"`` (1-based, as AG501 ``Ch11``) → 0-based indices, checked.

    With a :class:`~emacap.sensors.SensorLayout` for ``channels``, sensor names
    (``UI,LMA,RMA``, or an alias) are taken too; with a channel count, numbers only.
    """
    out = []
    for part in text.split(","):
        part = part.strip()
        if not isinstance(channels, int) and not part.isdigit():
            try:
                out.append(channels.parse_channel(part))
            except UsageError as e:
                raise UsageError(f"{option}: {e}") from None
            continue
        n_channels = channels if isinstance(channels, int) else channels.n_channels
        if not part.isdigit():
            raise UsageError(f"{option}: {part!r} is not a channel number (1-based, e.g. 11,12,13)")
        c = int(part)
        if not 1 <= c <= n_channels:
            raise UsageError(f"{option}: channel {c} out of range 1..{n_channels}")
        out.append(c - 1)
    return out


@contextmanager
def option_names(options: Mapping[str, str]) -> Iterator[None]:
    """Show the library's parameter names in errors as the options that set them.

    Library errors name parameters (``ref_channels: channel 17 out of range``).
    ``options`` maps each to its option (``{"ref_channels": "--refs"}``). A name
    with an underscore is replaced wherever it stands; a plain word (``mode``)
    only as the message's leading ``word:``, since it is also ordinary prose.
    """
    try:
        yield
    except (UsageError, CalibrationError) as e:
        msg = str(e)
        for param, opt in options.items():
            if "_" in param:
                msg = re.sub(rf"\b{re.escape(param)}\b", opt, msg)
            elif msg.startswith(f"{param}:"):
                msg = opt + msg[len(param) :]
        if msg == str(e):
            raise
        raise type(e)(msg) from None


# --- reading a positions file (info, convert, plot, …) -------------------------

#: The library's parameters of :func:`~emacap.formats.read_recording` and
#: :func:`~emacap.formats.write_recording` as the options that set them.
RECORDING_OPTIONS = {"layout": "--layout", "lenient": "--lenient", "version": "--version",
                     "est_binary": "--est-binary", "path": "OUT"}  # fmt: skip


def add_layout_option(p: Any) -> None:
    """``--layout`` alone, for commands that read a device rather than a file."""
    p.add_argument(
        "--layout",
        metavar="LAYOUT",
        help="sensor layout for the channel names and roles: built-in name or .toml/.json file "
        "(channels by 1-based number, docs/formats.md); default: the device's names",
    )


def add_input_options(p: Any) -> None:
    """``--layout`` and ``--lenient`` on an ``argparse`` parser: how a positions file
    is read (:func:`read_input`)."""
    p.add_argument(
        "--layout",
        metavar="LAYOUT",
        help="sensor layout for the channel names and roles: built-in name or .toml/.json file "
        "(channels by 1-based number, docs/formats.md)",
    )
    p.add_argument(
        "--lenient",
        action="store_true",
        help="read what would be refused, with a warning: a partial last .pos sample is "
        "dropped, positions no articulograph produces (|x|, |y|, |z| > 2 m, partly NaN) are kept",
    )


def layout_option(text: str | None) -> Any:
    """The :class:`~emacap.model.SensorLayout` ``--layout`` names (``None`` if not given)."""
    from ..model import SensorLayout

    if text is None:
        return None
    try:
        return SensorLayout.load(text)
    except UsageError as e:
        raise UsageError(f"--layout: {e}") from None


def read_input(path: Any, args: Any, reader: Callable[..., Any] | None = None) -> Any:
    """:func:`~emacap.formats.read_recording` (or ``reader``, called the same way) with
    ``--layout`` and ``--lenient``; an error names the options, and a refused
    implausible file says that ``--lenient`` reads it."""
    from ..api import read_recording
    from ..errors import FormatError
    from ..formats import ImplausibleDataError

    layout = layout_option(args.layout)
    with option_names(RECORDING_OPTIONS):
        try:
            return (reader or read_recording)(path, layout=layout, lenient=args.lenient)
        except ImplausibleDataError as e:
            raise FormatError(f"{e.message} (--lenient reads it anyway)", e.path, e.offset) from None
