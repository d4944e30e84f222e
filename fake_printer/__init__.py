"""fake_printer: a simulated Marlin 2 printer on a real serial link (pty or TCP).

`python -m fake_printer --pty` for any serial client; `FakePrinter(...)` in-process for tests.
fourdmesh never imports this package: it is the other end of the wire.
"""

from .config import PrinterConfig
from .firmware import Firmware
from .lines import checksum
from .server import FakePrinter

__all__ = ["FakePrinter", "Firmware", "PrinterConfig", "checksum"]
