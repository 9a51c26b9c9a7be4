"""The instrument-driver template: transports (fake, serial and VISA over stub modules),
the InstrumentDriver's retries and error mapping, the example goniometer driver, the
``driver:`` URI, and a plan acquired through the driver over the fake transport, faults
included, journaling exactly what the simulated device journals."""

import json
import sys
import types

import h5py
import numpy as np
import pytest

from slicejax.cli import _setup_jax, main
from slicejax.io import plan_file as PF
from slicejax.runner import devices as D
from slicejax.runner import drivers as DR
from slicejax.runner import plan as P
from slicejax.runner.acquire import AcquireOptions, acquire
from slicejax.runner.drivers.example import ExampleGoniometer, ExampleGoniometerSim
from slicejax.slices import Placement

MATERIAL = "kurt-red-velvet"
EXAMPLE = "driver:slicejax.runner.drivers.example.ExampleGoniometer"
FAST = AcquireOptions(retries=3, backoff_s=0.001, fsync=False, progress_interval_s=1e9)


def gonio(**kw):
    sim = ExampleGoniometerSim(MATERIAL)
    return ExampleGoniometer(DR.FakeTransport(sim), **kw), sim


# --------------------------------------------------------------------------- fake transport


def test_fake_transport_script_and_faults():
    t = DR.FakeTransport(script=[("PING", ["PONG"]), ("A", ["1", "2"]), ("B", ["b"])], greeting=["HELLO"])
    with pytest.raises(DR.TransportClosed):
        t.write_line("PING")
    t.open()
    assert t.read_line(1) == "HELLO"
    t.write_line("PING")
    assert t.read_line(1) == "PONG"
    with pytest.raises(DR.TransportTimeout):
        t.read_line(1)
    t.inject("garbled")
    t.write_line("A")
    assert t.read_line(1) != "1" and t.read_line(1) == "2"
    with pytest.raises(AssertionError, match="expected request 'B'"):
        t.write_line("C")
    with pytest.raises(ValueError, match="unknown"):
        t.inject("fire")
    # the transport errors are the runner's device errors
    assert DR.TransportTimeout is D.DeviceTimeout and DR.TransportClosed is D.DeviceDisconnected
    t.inject("disconnect")
    with pytest.raises(D.DeviceDisconnected):
        t.write_line("B")
    assert not t.is_open and t.sent == ["PING", "A", "C"]


# --------------------------------------------------------------------------- the driver


def test_driver_open_measure_close_and_status():
    drv, sim = gonio()
    info = drv.open()
    assert info["model"] == "GONIO-4" and info["driver"].endswith("example.ExampleGoniometer")
    assert drv.transport.sent == ["*IDN?", "HOME"]
    d = np.array([[30.0, 10.0, 45.0, 370.0], [0.0, 0.0, 60.0, 200.0]])
    sim.flags = {1: 2}  # the second reading: "lamp unstable"
    r = drv.measure(d)
    want = D.SimulatedDevice(MATERIAL).clean_values(d)
    assert np.array_equal(r.values, want) and r.status.tolist() == [0, 2]
    assert "MOVE 30.0 10.0 45.0 10.0" in drv.transport.sent  # phi sent in [0, 360)
    assert drv.stats()["readings"] == 2
    drv.close()
    assert not drv.transport.is_open


@pytest.mark.parametrize("faults", [("garbled",), ("timeout",), ("late",), ("garbled", "timeout")])
def test_a_lost_or_garbled_answer_is_retried_in_the_driver(faults):
    drv, _ = gonio()
    drv.open()
    drv.transport.inject(*faults)
    ref = D.SimulatedDevice(MATERIAL).clean_values(np.array([[20.0, 0, 40, 90]]))
    r = drv.measure([[20.0, 0, 40, 90]])
    assert np.array_equal(r.values, ref)  # a late (stale) answer was discarded, not read as the next
    assert drv.counters["timeouts"] + drv.counters["garbled"] == len(faults)


def test_retries_exhausted_raise_the_runners_errors():
    drv, _ = gonio(retries=1)
    drv.open()
    drv.transport.inject("garbled", "garbled")
    with pytest.raises(DR.GarbledReply) as e:
        drv.measure([[20.0, 0, 40, 90]])
    assert isinstance(e.value, D.DeviceError) and "garbled answer to 'MOVE" in str(e.value)
    drv.transport.inject("timeout", "timeout")
    with pytest.raises(D.DeviceTimeout, match="no answer to 'MOVE"):
        drv.measure([[20.0, 0, 40, 90]])
    drv.transport.inject("disconnect")
    with pytest.raises(D.DeviceDisconnected):  # at once, no local retry
        drv.measure([[20.0, 0, 40, 90]])


def test_refusals_lost_steps_and_wrong_instrument():
    drv, sim = gonio()
    drv.open()
    with pytest.raises(DR.InstrumentError, match="theta outside") as e:
        drv.measure([[95.0, 0, 40, 90]])
    assert isinstance(e.value, D.DeviceProtocolError)  # the run stops: retrying will not help

    class Slipping(ExampleGoniometerSim):
        def __call__(self, line):
            out = super().__call__(line)
            return ["OK AT 20.0 0.0 41.0 90.0"] if line.startswith("MOVE") else out

    drv = ExampleGoniometer(DR.FakeTransport(Slipping(MATERIAL)))
    drv.open()
    with pytest.raises(D.DeviceDisconnected, match="settled at"):
        drv.measure([[20.0, 0, 40, 90]])
    other = DR.FakeTransport(script=[("*IDN?", ["OTHER,THING,1,2"])])
    with pytest.raises(D.DeviceProtocolError, match="not an ACME GONIO-4"):
        ExampleGoniometer(other).open()
    assert not other.is_open  # a failed open leaves the link closed
    with pytest.raises(NotImplementedError):
        DR.InstrumentDriver(DR.FakeTransport(lambda s: [])).open()


# --------------------------------------------------------------------------- serial / VISA


def test_missing_transport_packages_are_named(monkeypatch):
    monkeypatch.setitem(sys.modules, "serial", None)  # import fails as if not installed
    monkeypatch.setitem(sys.modules, "pyvisa", None)
    with pytest.raises(DR.MissingTransport, match="pyserial"):
        DR.SerialTransport("/dev/ttyUSB0")
    with pytest.raises(DR.MissingTransport, match="pyvisa"):
        DR.VisaTransport("GPIB0::12::INSTR")
    for q, pkg in (("port=/dev/ttyUSB0", "pyserial"), ("resource=GPIB0::1::INSTR", "pyvisa")):
        with pytest.raises(D.DeviceURIError, match=f"needs the '{pkg}' package") as e:
            D.from_uri(f"{EXAMPLE}?{q}")
        assert "\n" not in str(e.value)


def _stub_serial(lines):
    """A stand-in for pyserial: a port whose input is ``lines`` (bytes)."""
    mod = types.ModuleType("serial")

    class SerialException(OSError):
        pass

    class SerialTimeoutException(SerialException):
        pass

    class Port:
        def __init__(self, url, **kw):
            if url == "/dev/none":
                raise SerialException("no such port")
            self.kw, self.out, self.inp, self.timeout = kw, bytearray(), bytearray(b"".join(lines)), None

        def write(self, b):
            self.out += b

        def flush(self):
            pass

        def read_until(self, eol, size):
            i = self.inp.find(eol)
            n = len(self.inp) if i < 0 else i + len(eol)
            out = bytes(self.inp[:n])
            del self.inp[:n]
            return out

        def reset_input_buffer(self):
            self.inp.clear()

        def close(self):
            pass

    mod.SerialException, mod.SerialTimeoutException = SerialException, SerialTimeoutException
    mod.serial_for_url = Port
    return mod


def test_serial_transport_over_a_stub(monkeypatch):
    monkeypatch.setitem(sys.modules, "serial", _stub_serial([b"ACME,GONIO-4,7,2.1\r\n", b"OK HO"]))
    t = DR.SerialTransport("loop://", 115200, eol="\r\n")
    with pytest.raises(DR.TransportClosed, match="not open"):
        t.read_line(1)
    t.open()
    assert t._dev.kw["baudrate"] == 115200
    t.write_line("*IDN?")
    assert bytes(t._dev.out) == b"*IDN?\r\n"
    assert t.read_line(1) == "ACME,GONIO-4,7,2.1"
    with pytest.raises(DR.TransportTimeout, match="no complete line"):  # a partial line
        t.read_line(0.5)
    with pytest.raises(DR.TransportClosed, match="cannot open"):
        DR.SerialTransport("/dev/none").open()


def test_visa_transport_over_a_stub(monkeypatch):
    mod = types.ModuleType("pyvisa")
    mod.errors = types.SimpleNamespace(Error=type("VisaError", (Exception,), {}))

    class VisaIOError(mod.errors.Error):
        def __init__(self, code):
            self.error_code = code

    mod.constants = types.SimpleNamespace(StatusCode=types.SimpleNamespace(error_timeout=-1073807339))

    class Inst:
        timeout, answers = None, ["RGB 1 2 3 0"]

        def write(self, s):
            self.last = s

        def read(self):
            if not self.answers:
                raise VisaIOError(-1073807339)
            return self.answers.pop(0) + "\n"

        def clear(self):
            pass

        def close(self):
            pass

    mod.ResourceManager = lambda backend: types.SimpleNamespace(open_resource=lambda r, **kw: Inst(),
                                                                close=lambda: None)
    monkeypatch.setitem(sys.modules, "pyvisa", mod)
    t = DR.VisaTransport("USB0::1::INSTR")
    t.open()
    t.write_line("READ?")
    assert t.read_line(2) == "RGB 1 2 3 0" and t._inst.timeout == 2000.0
    with pytest.raises(DR.TransportTimeout):
        t.read_line(2)


# --------------------------------------------------------------------------- URI


@pytest.mark.parametrize("uri, msg", [
    ("driver:", "a dotted Python name"),
    ("driver:ExampleGoniometer", "a dotted Python name"),
    ("driver:no_such_module.X", "cannot import 'no_such_module'"),
    ("driver:slicejax.runner.devices.TcpDevice", "not an InstrumentDriver subclass"),
    (f"{EXAMPLE}?fake={MATERIAL}&speed=3", "unknown parameter 'speed'"),
    (f"{EXAMPLE}?fake={MATERIAL}&fake={MATERIAL}", "given twice"),
    (f"{EXAMPLE}", "exactly one of port="),
    (f"{EXAMPLE}?fake={MATERIAL}&port=/dev/x", "fake= replaces"),
    (f"{EXAMPLE}?fake={MATERIAL}&timeout=-1", "timeout=-1.0 must be"),
    (f"{EXAMPLE}?fake={MATERIAL}&home=yes", "use 0 or 1"),
])
def test_bad_driver_uris_are_one_line(uri, msg):
    with pytest.raises(D.DeviceURIError, match=msg) as e:
        D.from_uri(uri)
    assert "\n" not in str(e.value)


def test_driver_uri_builds_the_driver():
    drv = D.from_uri(f"{EXAMPLE}?fake={MATERIAL}&timeout=2&retries=4&home=0")
    assert isinstance(drv, ExampleGoniometer) and isinstance(drv.transport, DR.FakeTransport)
    assert (drv.timeout, drv.retries, drv.home_on_open) == (2.0, 4, False)
    assert "driver:MODULE.CLASS" in D.URI_FORMS


# --------------------------------------------------------------------------- acquisition


def _read(path):
    with h5py.File(path) as f:
        g = f["samples"]
        return {k: g[k][...] for k in ("directions", "values", "step", "flag")}, dict(f.attrs)


def test_a_plan_is_acquired_through_the_driver_with_faults(tmp_path, capsys):
    """The runner drives the example driver (named by URI) over the fake transport; lost,
    garbled, late answers and dropped links along the way are retried (in the driver, or
    by the runner reopening it) and the journal equals the simulated device's."""
    _setup_jax()
    plan = P.make_plan(80, Placement(28.0, 180.0), "", estimate_material=None)
    uri = f"{EXAMPLE}?fake={MATERIAL}"
    drv = D.from_uri(uri)
    # after the greeting: garbled/late answers (driver retries), a drop and three lost
    # answers in a row (the runner reopens and repeats the request)
    drv.transport.inject("garbled", after=30).inject("late", after=40).inject("disconnect", after=25)
    drv.transport.inject("timeout", "timeout", "timeout", after=60)
    res = acquire(plan, drv, tmp_path / "drv.h5", uri=uri, options=FAST, log=lambda m: None)
    assert res.complete and res.n == 80
    assert res.device_errors == {"DeviceDisconnected": 1, "DeviceTimeout": 1}
    assert drv.transport.opens == 3 and res.device_stats["garbled"] == 1
    ref = acquire(plan, D.SimulatedDevice(MATERIAL), tmp_path / "sim.h5", options=FAST, log=lambda m: None)
    assert ref.complete
    (a, attrs), (b, _) = _read(tmp_path / "drv.h5"), _read(tmp_path / "sim.h5")
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert attrs["device"] == uri and "GONIO-4" in attrs["device_info"]
    # the same from the command line
    pf = PF.write_plan(plan, tmp_path / "p.json")
    rc = main(["acquire", str(pf), "--device", uri, "--journal", str(tmp_path / "cli.h5"), "--no-fsync", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["complete"] and out["n"] == 80
    assert all(np.array_equal(v, b[k]) for k, v in _read(tmp_path / "cli.h5")[0].items())
