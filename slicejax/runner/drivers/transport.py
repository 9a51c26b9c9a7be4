"""Line transports for instrument drivers: how bytes reach a real instrument.

A :class:`Transport` moves text lines: ``open()``, ``close()``, ``write_line(line)``,
``read_line(timeout)`` and ``reset_input()`` (discard what arrived unasked, e.g. a late
answer after a timeout). Its failures are already the runner's device errors:
:data:`TransportTimeout` is :class:`~slicejax.runner.devices.DeviceTimeout` and
:data:`TransportClosed` is :class:`~slicejax.runner.devices.DeviceDisconnected`, so the
runner closes, waits, reopens and retries without a driver translating anything.

* :class:`SerialTransport`: RS-232/USB serial through pyserial;
* :class:`VisaTransport`: GPIB/USBTMC/LXI through pyvisa;
* :class:`FakeTransport`: an instrument in-process (a responder function) with injectable
  faults, for tests and for trying a driver before the hardware exists.

pyserial and pyvisa are not dependencies of slicejax: each is imported when its transport
is built, and a missing one raises :class:`MissingTransport` naming the package to install.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Iterable

from slicejax.runner.device_types import DeviceDisconnected, DeviceTimeout

__all__ = ["Transport", "TransportTimeout", "TransportClosed", "MissingTransport", "SerialTransport",
           "VisaTransport", "FakeTransport", "FAKE_FAULTS"]

MAX_LINE = 1 << 16  # bytes; an instrument's answer line is far shorter


# aliases, not subclasses: the runner reports errors by class name, and a transport's
# failures are exactly the runner's two retryable kinds
TransportTimeout = DeviceTimeout  # no complete line arrived within the timeout
TransportClosed = DeviceDisconnected  # the link is gone (unplugged, closed, never opened)


class MissingTransport(ImportError):
    """The package a transport needs (pyserial, pyvisa) is not installed."""


def _check_timeout(timeout: float) -> float:
    t = float(timeout)
    if not (math.isfinite(t) and t > 0):
        raise ValueError(f"timeout={timeout!r} must be finite seconds > 0")
    return t


class Transport:
    """A bidirectional text-line link to an instrument (the interface a driver uses).

    Subclasses implement :meth:`open`, :meth:`close`, :meth:`write_line` and
    :meth:`read_line`; :meth:`reset_input` defaults to doing nothing.
    """

    name = "transport"

    def open(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def write_line(self, line: str) -> None:
        """Send one line (the transport adds the line terminator)."""
        raise NotImplementedError

    def read_line(self, timeout: float) -> str:
        """One line without its terminator, or :class:`TransportTimeout` after ``timeout``
        seconds, or :class:`TransportClosed`."""
        raise NotImplementedError

    def reset_input(self) -> None:
        """Discard input that arrived but was not read (stale answers)."""

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()


def _import(module: str, package: str, transport: str):
    try:
        return __import__(module)
    except ImportError:
        raise MissingTransport(f"{transport} needs the {package!r} package, which is not installed "
                               f"(pip install {package}); it is not a dependency of slicejax") from None


class SerialTransport(Transport):
    """A serial port through pyserial (imported when the transport is built).

    Args:
        port: e.g. ``/dev/ttyUSB0``, ``COM3`` or a pyserial URL (``loop://``).
        baudrate, bytesize, parity, stopbits: the line settings of the instrument's manual.
        eol: the line terminator the instrument uses (both directions).
        encoding: text encoding of the lines.
    """

    name = "serial"

    def __init__(self, port: str, baudrate: int = 9600, *, bytesize: int = 8, parity: str = "N",
                 stopbits: float = 1, eol: str = "\n", encoding: str = "ascii"):
        self._serial = _import("serial", "pyserial", "SerialTransport")
        self.port, self.baudrate = str(port), int(baudrate)
        self.settings = {"bytesize": bytesize, "parity": parity, "stopbits": stopbits}
        self.eol, self.encoding = eol, encoding
        self._dev = None

    def open(self) -> None:
        self.close()
        try:
            self._dev = self._serial.serial_for_url(self.port, baudrate=self.baudrate, timeout=1.0,
                                                    write_timeout=5.0, **self.settings)
        except (self._serial.SerialException, OSError) as e:
            raise TransportClosed(f"serial {self.port}: cannot open ({e})") from None

    def close(self) -> None:
        if self._dev is not None:
            try:
                self._dev.close()
            except (self._serial.SerialException, OSError):
                pass
        self._dev = None

    def _need(self):
        if self._dev is None:
            raise TransportClosed(f"serial {self.port}: not open")
        return self._dev

    def write_line(self, line: str) -> None:
        dev = self._need()
        try:
            dev.write((line + self.eol).encode(self.encoding))
            dev.flush()
        except self._serial.SerialTimeoutException:
            raise TransportTimeout(f"serial {self.port}: write timeout (the instrument does not read)") from None
        except (self._serial.SerialException, OSError) as e:
            self.close()
            raise TransportClosed(f"serial {self.port}: {e}") from None

    def read_line(self, timeout: float) -> str:
        dev = self._need()
        eol = self.eol.encode(self.encoding)
        try:
            dev.timeout = _check_timeout(timeout)
            raw = dev.read_until(eol, MAX_LINE)
        except (self._serial.SerialException, OSError) as e:
            self.close()
            raise TransportClosed(f"serial {self.port}: {e}") from None
        if not raw.endswith(eol):
            # a partial line: the rest may still come; drop it so the next answer starts clean
            self.reset_input()
            raise TransportTimeout(f"serial {self.port}: no complete line within {timeout:g} s")
        return raw[: -len(eol)].decode(self.encoding, "replace").strip()

    def reset_input(self) -> None:
        if self._dev is not None:
            try:
                self._dev.reset_input_buffer()
            except (self._serial.SerialException, OSError):
                pass


class VisaTransport(Transport):
    """A VISA resource (GPIB, USBTMC, TCPIP::...::INSTR) through pyvisa (imported when the
    transport is built).

    Args:
        resource: the VISA resource name, e.g. ``GPIB0::12::INSTR``.
        backend: the pyvisa backend (``""``: the default; ``"@py"``: pyvisa-py).
        read_termination, write_termination: the instrument's line terminators.
    """

    name = "visa"

    def __init__(self, resource: str, *, backend: str = "", read_termination: str = "\n",
                 write_termination: str = "\n"):
        self._visa = _import("pyvisa", "pyvisa", "VisaTransport")
        self.resource, self.backend = str(resource), backend
        self.terms = {"read_termination": read_termination, "write_termination": write_termination}
        self._rm = self._inst = None

    def open(self) -> None:
        self.close()
        try:
            self._rm = self._visa.ResourceManager(self.backend)
            self._inst = self._rm.open_resource(self.resource, **self.terms)
        except (self._visa.errors.Error, OSError, ValueError) as e:
            self.close()
            raise TransportClosed(f"visa {self.resource}: cannot open ({e})") from None

    def close(self) -> None:
        for obj in (self._inst, self._rm):
            if obj is not None:
                try:
                    obj.close()
                except (self._visa.errors.Error, OSError):
                    pass
        self._rm = self._inst = None

    def _need(self):
        if self._inst is None:
            raise TransportClosed(f"visa {self.resource}: not open")
        return self._inst

    def _failed(self, e) -> Exception:
        tmo = getattr(self._visa.constants.StatusCode, "error_timeout", None)
        if getattr(e, "error_code", None) == tmo:
            return TransportTimeout(f"visa {self.resource}: timeout ({e})")
        self.close()
        return TransportClosed(f"visa {self.resource}: {e}")

    def write_line(self, line: str) -> None:
        inst = self._need()
        try:
            inst.write(line)
        except (self._visa.errors.Error, OSError) as e:
            raise self._failed(e) from None

    def read_line(self, timeout: float) -> str:
        inst = self._need()
        try:
            inst.timeout = _check_timeout(timeout) * 1000.0  # pyvisa: milliseconds
            return inst.read().strip()
        except (self._visa.errors.Error, OSError) as e:
            raise self._failed(e) from None

    def reset_input(self) -> None:
        if self._inst is not None:
            try:
                self._inst.clear()
            except (self._visa.errors.Error, OSError):
                pass


FAKE_FAULTS = {
    "timeout": "the answer to the next request never comes (it is lost)",
    "late": "the answer to the next request comes only after a timeout (a stale line)",
    "garbled": "the next answer line arrives with noise in it",
    "disconnect": "the link drops at the next request (until the transport is reopened)",
}


class FakeTransport(Transport):
    """An instrument in-process: each written line goes to ``respond(line) -> [lines]``,
    and the answer lines are read back. Faults are scheduled with :meth:`inject`; the
    transport never sleeps (a timeout is raised at once).

    Args:
        respond: the instrument; returns the answer lines to a request (possibly none).
        script: instead of ``respond``, a list of (expected request, [answer lines]) met in
            order; a request other than the next expected one raises AssertionError.
        greeting: lines the instrument sends when the link opens.

    Attributes:
        sent: every line written, in order; ``opens``/``closes``: counters.
    """

    name = "fake"

    def __init__(self, respond: Callable[[str], Iterable[str]] | None = None, *,
                 script: Iterable[tuple[str, Iterable[str]]] | None = None, greeting: Iterable[str] = ()):
        if (respond is None) == (script is None):
            raise ValueError("give either respond or script")
        if script is not None:
            steps = deque((q, list(a)) for q, a in script)

            def respond(line, steps=steps):
                if not steps:
                    raise AssertionError(f"unexpected request {line!r}: the script is done")
                q, a = steps.popleft()
                if q != line:
                    raise AssertionError(f"expected request {q!r}, got {line!r}")
                return a

            self.script = steps
        self.respond = respond
        self.greeting = list(greeting)
        self.sent: list[str] = []
        self.opens = self.closes = 0
        self._faults: deque[str | None] = deque()
        self._inbox: deque[str] = deque()
        self._late: list[str] = []
        self._open = False

    def inject(self, *kinds: str, after: int = 0) -> FakeTransport:
        """Schedule faults, one per coming request, in order (see :data:`FAKE_FAULTS`),
        starting after ``after`` more requests that go through untouched (appended to
        what is already scheduled)."""
        self._faults.extend([None] * int(after))
        for k in kinds:
            if k not in FAKE_FAULTS:
                raise ValueError(f"fault {k!r} is unknown; known: {', '.join(FAKE_FAULTS)}")
            self._faults.append(k)
        return self

    @property
    def is_open(self) -> bool:
        return self._open

    def open(self) -> None:
        self.opens += 1
        self._open = True
        self._inbox = deque(self.greeting)
        self._late = []

    def close(self) -> None:
        if self._open:
            self.closes += 1
        self._open = False
        self._inbox.clear()

    def write_line(self, line: str) -> None:
        if not self._open:
            raise TransportClosed("fake: not open")
        fault = self._faults.popleft() if self._faults else None
        if fault == "disconnect":
            self.close()
            raise TransportClosed("fake: the link dropped")
        self.sent.append(line)
        answer = [str(a) for a in self.respond(line)]
        if fault == "timeout":
            return
        if fault == "late":
            self._late.extend(answer)
            return
        if fault == "garbled" and answer:
            answer[0] = "\x15#?" + answer[0][::-1][: max(1, len(answer[0]) // 2)]
        self._inbox.extend(answer)

    def read_line(self, timeout: float) -> str:
        _check_timeout(timeout)
        if not self._open:
            raise TransportClosed("fake: not open")
        if not self._inbox:
            # what was late arrives now, after the reader gave up on it
            self._inbox.extend(self._late)
            self._late = []
            raise TransportTimeout(f"fake: no line within {timeout:g} s")
        return self._inbox.popleft()

    def reset_input(self) -> None:
        self._inbox.clear()
        self._late = []
