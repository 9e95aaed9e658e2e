"""Wire codecs with no transport in them: bytes in, :class:`~emacap.model.FrameBlock` s out.

:mod:`~emacap.protocols.ema1` is the EMA1 device stream (``docs/protocol.md``),
:mod:`~emacap.protocols.rtc3d` the NDI Wave real-time protocol
(``docs/devices.md``). Devices, simulators and file formats all use them; they
import nothing from those packages.
"""
