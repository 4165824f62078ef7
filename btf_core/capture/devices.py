"""Which scanners are there: SANE's list, plus USB scanners that SANE has no working backend for.

SANE (through python-sane) owns and drives scanners. pyusb is used only for a read-only look at the USB
bus, so that a scanner that is plugged in but invisible to SANE (the Epson Perfection V550 Photo,
USB 04b8:013b, needs Epson's own non-free backend) gets a message that says what to install, instead
of an empty list. When libusb cannot be loaded, that part is reported as unavailable; SANE's list is
unaffected.

Environment
-----------
``BTF_LIBUSB``
    Path of the libusb-1.0 shared library to load instead of the system's (e.g. a Homebrew or
    vcpkg build).

Examples
--------
>>> KNOWN_UNSUPPORTED[(0x04B8, 0x013B)].name
'Epson Perfection V550 Photo'
>>> usb_id(0x04B8, 0x013B)
'04b8:013b'
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import sys
import threading
from dataclasses import asdict, dataclass, field
from pathlib import Path

from .errors import ScannerError, ScannerUnavailable

#: SANE's hwdb of the USB scanners its free backends support (Debian: libsane1).
SANE_HWDB = Path("/usr/lib/udev/hwdb.d/20-sane.hwdb")

INSTALL_SANE = ("install SANE and python-sane: `make setup` does it (tools/install-system-packages.sh installs "
                "sane-utils, libsane-dev, libusb-1.0-0; tools/python-sane.lock builds python-sane)")

_EPKOWA = ("Epson's Image Scan! backend `epkowa` (package iscan) with the model's plugin bundle, or Epson Scan 2 "
           "(epsonscan2) with its non-free plugin; both from Epson's download site (search for the model and "
           "'Linux'), not from Debian. After installing, `scanimage -L` (and `btf scanners`) lists it as "
           "epkowa:... or epsonscan2:...")


@dataclass(frozen=True)
class KnownScanner:
    """A USB scanner that Debian's free SANE backends do not drive, and what it needs instead."""

    name: str
    needs: str


#: USB (vendor, product) -> scanner without a free SANE backend. Sources: nixpkgs' epkowa plugins
#: (``registry --add interpreter usb 0x04b8 0x013b``) and the epsonscan2 packaging (docs/sources.md,
#: scanner photometry 3); none has an entry in SANE's 20-sane.hwdb.
KNOWN_UNSUPPORTED: dict[tuple[int, int], KnownScanner] = {
    (0x04B8, 0x013B): KnownScanner("Epson Perfection V550 Photo",
                                   "the iscan-perfection-v550-bundle (libiscan-plugin-perfection-v550 and the "
                                   "firmware esfweb.bin) for " + _EPKOWA),
    (0x04B8, 0x013A): KnownScanner("Epson Perfection V600 Photo", "the V600 plugin bundle for " + _EPKOWA),
    (0x04B8, 0x0130): KnownScanner("Epson Perfection V500 Photo", "the V500 plugin bundle for " + _EPKOWA),
    (0x04B8, 0x0142): KnownScanner("Epson Perfection V33/V330 Photo", "the V330 plugin bundle for " + _EPKOWA),
    (0x04B8, 0x014A): KnownScanner("Epson Perfection V37/V370", "the V370 plugin bundle for " + _EPKOWA),
    (0x04B8, 0x013C): KnownScanner("Epson Perfection V19", "the V19 plugin bundle for " + _EPKOWA),
    (0x04B8, 0x013D): KnownScanner("Epson Perfection V39", "the V39 plugin bundle for " + _EPKOWA),
}


def usb_id(vendor: int, product: int) -> str:
    """``vvvv:pppp`` in lower-case hex, as lsusb prints it."""
    return f"{vendor:04x}:{product:04x}"


@dataclass(frozen=True)
class SaneDevice:
    """A device SANE lists: ``name`` is what ``-d`` takes (e.g. ``test:0``, ``epkowa:interpreter:001:005``)."""

    name: str
    vendor: str
    model: str
    type: str


@dataclass(frozen=True)
class UsbScanner:
    """A scanner found on the USB bus by pyusb.

    ``status``: ``"sane"`` (SANE lists it: ``sane_name``), ``"unsupported"`` (a known model with no free
    backend: ``advice`` says what to install) or ``"not-listed"`` (SANE's hwdb knows the model, but SANE
    does not list it: usually permissions or a disabled backend).
    """

    vendor_id: int
    product_id: int
    bus: int | None
    address: int | None
    name: str
    status: str
    sane_name: str | None = None
    advice: str = ""

    @property
    def id(self) -> str:
        return usb_id(self.vendor_id, self.product_id)


@dataclass
class ScannerReport:
    """What ``btf scanners`` prints: SANE's devices and the USB look-up, each with its error if any."""

    sane: list[SaneDevice] = field(default_factory=list)
    sane_error: str | None = None
    usb: list[UsbScanner] = field(default_factory=list)
    usb_error: str | None = None
    sane_version: str | None = None

    def to_json(self) -> dict:
        return {"sane": [asdict(d) for d in self.sane], "sane_error": self.sane_error,
                "sane_version": self.sane_version,
                "usb": [{**asdict(u), "id": u.id} for u in self.usb], "usb_error": self.usb_error}

    def lines(self) -> list[str]:
        """Human-readable report, one finding per line."""
        out = []
        if self.sane_error:
            out.append(f"SANE: {self.sane_error}")
        elif not self.sane:
            out.append("SANE sees no scanner (check that it is connected and switched on; `scanimage -L` "
                       "should list it; network scanners need sane-airscan or the vendor's backend)")
        else:
            out.append(f"SANE {self.sane_version or ''} sees {len(self.sane)} scanner(s); "
                       "use the name with btf capture -d NAME:".replace("  ", " "))
            for d in self.sane:
                out.append(f"  {d.name}  {d.vendor} {d.model} ({d.type})")
        if self.usb_error:
            out.append(f"USB: {self.usb_error}")
        else:
            unsupported = [u for u in self.usb if u.status != "sane"]
            if not unsupported:
                out.append("USB: no scanner without a working SANE backend is plugged in"
                           + (f" ({len(self.usb)} listed by SANE)" if self.usb else ""))
            for u in unsupported:
                where = f" on bus {u.bus:03d} device {u.address:03d}" if u.bus is not None else ""
                out.append(f"USB: {u.name} ({u.id}){where} is plugged in, but SANE does not list it: {u.advice}")
        return out


# ---- SANE -------------------------------------------------------------------------------------

_sane_lock = threading.RLock()
_sane_state: dict = {}


def sane_module():
    """python-sane, initialised once per process (``sane.init``); thread-safe.

    Raises
    ------
    ScannerUnavailable
        python-sane or libsane is missing.
    """
    with _sane_lock:
        if "module" in _sane_state:
            return _sane_state["module"]
        try:
            import sane
        except ImportError as e:
            raise ScannerUnavailable(f"python-sane cannot be imported ({e}); {INSTALL_SANE}") from None
        try:
            version = sane.init()
        except Exception as e:  # _sane.error: no usable libsane
            raise ScannerUnavailable(f"SANE could not be initialised ({e}); {INSTALL_SANE}") from None
        code = version[0]
        _sane_state["version"] = f"{code >> 24 & 0xFF}.{code >> 16 & 0xFF}.{code & 0xFFFF}"
        _preload_unwinder()
        _sane_state["module"] = sane
        return sane


def _preload_unwinder():
    """Load libgcc_s now. Backends that cancel their reader thread (sanei_thread with pthreads) make
    glibc load it inside the cancelled thread on the first cancel; seen once with the loader's lock
    left held, and the process hung at exit (see acquire._CANCEL_GRACE_S for the measured rates)."""
    if sys.platform.startswith("linux"):
        import ctypes
        with contextlib.suppress(OSError):
            _sane_state["libgcc_s"] = ctypes.CDLL("libgcc_s.so.1")


def sane_version() -> str:
    """SANE's version as ``major.minor.build`` (what ``scanimage --version`` calls the backend version)."""
    sane_module()
    return _sane_state["version"]


def sane_lock() -> threading.RLock:
    """The lock that serialises calls into SANE's global state (device lists, open)."""
    return _sane_lock


def sane_devices() -> list[SaneDevice]:
    """The devices SANE lists now (``scanimage -L``)."""
    sane = sane_module()
    with _sane_lock:
        try:
            found = sane.get_devices()
        except Exception as e:
            raise ScannerError(f"SANE could not list devices: {e}", status=str(e)) from None
    return [SaneDevice(*(str(v) for v in d[:4])) for d in found]


# ---- USB --------------------------------------------------------------------------------------

INSTALL_LIBUSB = ("install libusb 1.0 (Debian/Ubuntu: apt-get install libusb-1.0-0; macOS: brew install libusb) "
                  "to find USB scanners that SANE has no backend for")


def _libusb_backend():
    """pyusb's libusb-1.0 backend, or raise ScannerUnavailable saying why it could not be loaded."""
    try:
        import usb.backend.libusb1 as libusb1
    except ImportError as e:
        raise ScannerUnavailable(f"pyusb cannot be imported ({e}); `make setup` installs it") from None
    path = os.environ.get("BTF_LIBUSB")
    finder = (lambda _name: path) if path else None
    # pyusb logs its own failure through logging; without handlers Python would print it as a stray
    # warning. The reason goes into our message instead.
    log = logging.getLogger("usb")
    level = log.level
    log.setLevel(logging.CRITICAL + 1)
    try:
        backend = libusb1.get_backend(find_library=finder)
    finally:
        log.setLevel(level)
    if backend is None:
        where = f" from BTF_LIBUSB={path}" if path else ""
        raise ScannerUnavailable(f"libusb 1.0 is missing or could not be loaded{where}; {INSTALL_LIBUSB}")
    return backend


def sane_hwdb(path=SANE_HWDB) -> dict[tuple[int, int], str]:
    """USB IDs of the scanners SANE's free backends support, from its hwdb file: {(vid, pid): names}.

    A missing file gives an empty table (other systems keep it elsewhere or not at all).
    """
    table: dict[tuple[int, int], str] = {}
    try:
        text = Path(path).read_text(encoding="utf-8", errors="replace")
    except OSError:
        return table
    comment = ""
    for line in text.splitlines():
        if line.startswith("#"):
            comment = line[1:].strip()
            continue
        m = re.match(r"usb:v([0-9A-Fa-f]{4})p([0-9A-Fa-f]{4})", line)
        if m:
            table[(int(m[1], 16), int(m[2], 16))] = comment
    return table


def _sane_name_for(bus, address, sane: list[SaneDevice]) -> str | None:
    # USB backends name devices ...:BBB:DDD (bus, device address), e.g. epkowa:interpreter:001:005.
    if bus is None or address is None:
        return None
    suffix = f"{int(bus):03d}:{int(address):03d}"
    for d in sane:
        if d.name.endswith(suffix):
            return d.name
    return None


def usb_scanners(sane: list[SaneDevice] | None = None, *, hwdb: dict | None = None) -> list[UsbScanner]:
    """USB devices that are scanners this module knows of (its table or SANE's hwdb), read-only.

    Parameters
    ----------
    sane : list of SaneDevice, optional
        SANE's current list, to tell which of them SANE drives (matched by USB bus and address).
    hwdb : dict, optional
        :func:`sane_hwdb`'s table (read from the system when omitted).

    Raises
    ------
    ScannerUnavailable
        pyusb or libusb is missing.
    """
    backend = _libusb_backend()
    import usb.core
    sane = sane or []
    hwdb = sane_hwdb() if hwdb is None else hwdb
    try:
        devices = list(usb.core.find(find_all=True, backend=backend))
    except usb.core.NoBackendError as e:  # pragma: no cover - the backend was loaded above
        raise ScannerUnavailable(f"libusb: {e}; {INSTALL_LIBUSB}") from None
    except usb.core.USBError as e:
        raise ScannerError(f"the USB bus could not be listed: {e}") from None
    found = []
    for dev in devices:
        u = classify_usb(int(dev.idVendor), int(dev.idProduct), getattr(dev, "bus", None),
                         getattr(dev, "address", None), sane, hwdb)
        if u is not None:
            found.append(u)
    return found


def classify_usb(vendor: int, product: int, bus, address, sane: list[SaneDevice], hwdb: dict) -> UsbScanner | None:
    """What one USB device is to ``btf scanners``: None when it is not a scanner this module knows of.

    Parameters
    ----------
    vendor, product : int
        USB IDs.
    bus, address : int or None
        Where it is plugged in (USB backends put ``BBB:DDD`` at the end of their SANE names).
    sane : list of SaneDevice
        SANE's current list.
    hwdb : dict
        :func:`sane_hwdb`'s table.
    """
    key = (int(vendor), int(product))
    known = KNOWN_UNSUPPORTED.get(key)
    if known is None and key not in hwdb:
        return None
    listed = _sane_name_for(bus, address, sane)
    name = known.name if known else (hwdb[key] or usb_id(*key))
    if listed:
        return UsbScanner(key[0], key[1], bus, address, name, "sane", listed)
    if known is not None:
        return UsbScanner(key[0], key[1], bus, address, name, "unsupported", advice=f"it needs {known.needs}")
    return UsbScanner(key[0], key[1], bus, address, name, "not-listed",
                      advice="SANE's free backends support this model, but SANE does not list it: check that this "
                             "user may access the device (group `scanner`, udev rules from libsane1), that its "
                             "backend is enabled in /etc/sane.d/dll.conf, and `sane-find-scanner`")


def list_scanners() -> ScannerReport:
    """SANE's devices and the USB look-up, each failure reported in the result rather than raised."""
    r = ScannerReport()
    try:
        r.sane = sane_devices()
        r.sane_version = sane_version()
    except ScannerError as e:
        r.sane_error = str(e)
    try:
        r.usb = usb_scanners(r.sane)
    except ScannerError as e:
        r.usb_error = str(e)
    return r
