"""Does a servo drive's EDS/DCF hold what the CiA 402 CAN backend needs?

The backend runs the drive in CSP: controlword and target position in RPDO1, statusword and
position actual in TPDO1 on every SYNC, the cycle through 0x60C2 and/or 0x1006, heartbeat,
software limits. A drive lacking one of these fails on the bus with an SDO abort, late and
obscurely; checking its description first names the missing object before anything is wired.
:func:`load_od` is the loader the backend should use too: it reads what canopen's own
``open()`` chokes on (a UTF-8 BOM, Latin-1 names) and makes any parser failure one line.
"""

from __future__ import annotations

import configparser
import io
import logging
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass
from functools import partial
from logging.handlers import BufferingHandler
from pathlib import Path
from typing import Literal

import canopen
from canopen.objectdictionary import ObjectDictionary, ODArray, ODRecord, ODVariable

CSP_BIT = 7
#: PDO mapping entries the backend needs: index << 16 | subindex << 8 | bit length.
RPDO1_LAYOUT = (0x60400010, 0x607A0020)
TPDO1_LAYOUT = (0x60410010, 0x60640020)

#: CiA 301/402 names: findings name an object alike for every vendor, and one a file lacks.
# fmt: off
NAMES = {
    0x1006: "Communication cycle period",   0x1016: "Consumer heartbeat time",
    0x1017: "Producer heartbeat time",      0x1400: "RPDO1 communication parameter",
    0x1600: "RPDO1 mapping parameter",      0x1800: "TPDO1 communication parameter",
    0x1A00: "TPDO1 mapping parameter",      0x603F: "Error code",
    0x6007: "Abort connection option code",
    0x6040: "Controlword",                  0x6041: "Statusword",
    0x605A: "Quick stop option code",       0x6060: "Modes of operation",
    0x6061: "Modes of operation display",   0x6064: "Position actual value",
    0x6065: "Following error window",       0x607A: "Target position",
    0x607D: "Software position limit",      0x6085: "Quick stop deceleration",
    0x60C2: "Interpolation time period",    0x6502: "Supported drive modes",
}
# fmt: on

#: (index, subindex, needed access, must be PDO-mappable, what the backend does with it)
_REQUIRED = (
    (0x6040, None, "writable", True, "the backend drives the state machine with it in RPDO1"),
    (0x6041, None, "readable", True, "the backend follows the state machine in TPDO1"),
    (0x607A, None, "writable", True, "the backend writes the CSP setpoint to it in RPDO1"),
    (0x6064, None, "readable", True, "the backend reads the position from it in TPDO1"),
    (0x6060, None, "writable", False, "the backend selects CSP (8) through it"),
    (0x6061, None, "readable", False, "the backend confirms CSP through it"),
    (0x1017, None, "writable", False, "the backend sets the drive's heartbeat"),
    (0x607D, 1, "writable", False, "the backend writes the stage's lower limit"),
    (0x607D, 2, "writable", False, "the backend writes the stage's upper limit"),
)

#: CiA 301 data types, by code, as the backend maps and writes each object.
TYPE_NAMES = {
    0x0001: "BOOLEAN", 0x0002: "INTEGER8", 0x0003: "INTEGER16", 0x0004: "INTEGER32",
    0x0005: "UNSIGNED8", 0x0006: "UNSIGNED16", 0x0007: "UNSIGNED32",
}  # fmt: skip
_TYPES = {
    (0x6040, None): 0x0006, (0x6041, None): 0x0006, (0x607A, None): 0x0004,
    (0x6064, None): 0x0004, (0x6060, None): 0x0002, (0x6061, None): 0x0002,
    (0x1017, None): 0x0006, (0x607D, 1): 0x0004, (0x607D, 2): 0x0004,
    (0x6502, None): 0x0007, (0x60C2, 1): 0x0005, (0x60C2, 2): 0x0002,
    (0x1006, None): 0x0007,
}  # fmt: skip
_BITS = {0x0001: 1, 0x0002: 8, 0x0003: 16, 0x0004: 32, 0x0005: 8, 0x0006: 16, 0x0007: 32}

#: Objects the backend runs without, and what is lost then.
_OPTIONAL = (
    (
        0x1016,
        "the drive cannot watch stagectl's heartbeat and keeps going if stagectl dies;"
        " bring-up refuses it unless consumer_heartbeat_ms = 0",
    ),
    (
        0x6007,
        "what the drive does when it loses stagectl is its own default;"
        " bring-up refuses it unless consumer_heartbeat_ms = 0",
    ),
    (0x6065, "the following error window stays at the drive's built-in value"),
    (0x605A, "what a quick stop does is up to the drive"),
    (0x6085, "the quick stop ramp is the drive's built-in one"),
    (0x603F, "drive faults are reported without an error code"),
)


class EdsError(Exception):
    """The file cannot be used at all: missing, unreadable or not parseable as an EDS/DCF."""

    def __init__(self, path: Path, problem: str) -> None:
        self.path = path
        self.problem = " ".join(problem.split())
        super().__init__(f"{path.name}: {self.problem}")


@dataclass(frozen=True)
class Finding:
    """One thing the backend needs and the file does not give (error) or gives poorly."""

    severity: Literal["error", "warning"]
    index: int
    subindex: int | None
    message: str

    def __str__(self) -> str:
        sub = "" if self.subindex is None else f"sub{self.subindex}"
        return f"0x{self.index:04X}{sub} {NAMES.get(self.index, 'object')}: {self.message}"


@dataclass(frozen=True)
class EdsReport:
    """The verdict on one file, with what the CLI prints."""

    path: Path
    node_id: int
    product_name: str | None
    findings: tuple[Finding, ...]

    @property
    def ok(self) -> bool:
        return all(f.severity != "error" for f in self.findings)

    def lines(self) -> list[str]:
        product = self.product_name or "no ProductName"
        out = [f"{self.path.name}: {product} (node-ID {self.node_id})"]
        out += [f"{f.severity}: {f}" for f in self.findings]
        e = sum(f.severity == "error" for f in self.findings)
        w = len(self.findings) - e
        counts = f"{e} error{'s' * (e != 1)}, {w} warning{'s' * (w != 1)}"
        verdict = "usable" if self.ok else "NOT usable"
        out.append(f"{self.path.name}: {verdict} by the CAN backend: {counts}")
        return out


def _describe(exc: Exception, text: str) -> str:
    """One line saying where the file breaks the parser, in the file's own terms."""
    lines = [line.strip() for line in text.split("\n")] + [""]
    if isinstance(exc, configparser.MissingSectionHeaderError):
        return f"line {exc.lineno}: {lines[exc.lineno - 1][:60]!r} comes before any [section]"
    if isinstance(exc, configparser.ParsingError) and exc.errors:
        lineno = exc.errors[0][0]
        bad = lines[lineno - 1]
        more = f" (and {len(exc.errors) - 1} more bad lines)" if len(exc.errors) > 1 else ""
        if bad.startswith("[") and "]" not in bad:
            return f"line {lineno}: section header {bad[:60]!r} is not closed{more}"
        return f"line {lineno}: {bad[:60]!r} is neither [section] nor key=value{more}"
    if isinstance(exc, configparser.DuplicateSectionError):
        return f"line {exc.lineno}: section [{exc.section}] appears twice"
    if isinstance(exc, configparser.DuplicateOptionError):
        return f"line {exc.lineno}: [{exc.section}] sets {exc.option} twice"
    if isinstance(exc, configparser.NoOptionError):
        why = " (canopen needs all of Dummy0001..Dummy0007)" if "Dummy" in exc.option else ""
        return f"[{exc.section}] lacks {exc.option}{why}"
    if isinstance(exc, KeyError):
        return f"a sub-index section comes before or without its object: {exc.args[0]}"
    if isinstance(exc, ValueError) and (quoted := re.search(r"'([^']*)'$", str(exc))):
        for lineno, line in enumerate(lines, start=1):
            if "=" in line and line.partition("=")[2].split(";")[0].strip() == quoted[1]:
                return f"line {lineno}: {line[:60]!r} is not a number"
    return f"{type(exc).__name__}: {exc}"


def load_od(path: str | Path, node_id: int) -> ObjectDictionary:
    """Import an EDS/DCF for the drive at ``node_id`` (``$NODEID`` COB-IDs need it)."""
    path = Path(path)
    if not 1 <= node_id <= 127:
        raise ValueError(f"node-ID {node_id} is outside 1..127")
    if path.suffix.lower() not in (".eds", ".dcf"):
        raise EdsError(path, f"not an EDS/DCF: expected .eds or .dcf, not {path.suffix!r}")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise EdsError(path, f"cannot read {path}: {exc.strerror or exc}") from exc
    if not data.strip():
        raise EdsError(path, "empty file")
    if b"\x00" in data:
        raise EdsError(path, "binary data, not an EDS (an INI text file)")
    data = data.removeprefix(b"\xef\xbb\xbf")  # a UTF-8 BOM would hide the first [section]
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = data.decode("latin-1")  # vendor files carry cp1252 names; ASCII is all we read
    stream = io.StringIO(text)
    stream.name = path.name  # import_od picks the format from the name's suffix
    # canopen's log records are held while it imports: a broken file then gets one line only
    log, held = logging.getLogger("canopen"), BufferingHandler(capacity=1 << 20)
    propagate, log.propagate = log.propagate, False
    log.addHandler(held)
    try:
        od = canopen.import_od(stream, node_id=node_id)
    except Exception as exc:
        # What canopen cannot import, the backend cannot use, whatever the exception.
        raise EdsError(path, f"not a valid EDS: {_describe(exc, text)}") from exc
    finally:
        log.removeHandler(held)
        log.propagate = propagate
    if len(od) == 0:
        raise EdsError(path, "not a valid EDS: it holds no objects (no [1000]-style sections)")
    for record in held.buffer:  # the file is usable: what canopen said is worth hearing
        logging.getLogger(record.name).handle(record)
    return od


def _val(var: ODVariable) -> int | None:
    """The value as the drive will start with it: a DCF's ParameterValue, else DefaultValue."""
    raw = var.value if var.value is not None else var.default
    return raw if isinstance(raw, int) and not isinstance(raw, bool) else None


def _var(od: ObjectDictionary, index: int, sub: int | None = None) -> ODVariable | None:
    obj = od.get(index)
    if sub is not None and isinstance(obj, ODRecord | ODArray):
        obj = obj.subindices.get(sub)  # not obj[sub]: an ODArray invents missing members
    elif sub is not None:
        return None
    return obj if isinstance(obj, ODVariable) else None


_err = partial(Finding, "error")
_warn = partial(Finding, "warning")


def _check_pdo(
    od: ObjectDictionary, comm: int, mapping: int, layout: tuple[int, int]
) -> Iterator[Finding]:
    for sub, what in ((1, "COB-ID"), (2, "transmission type")):
        if _var(od, comm, sub) is None:
            yield _err(comm, sub, f"missing: the backend sets the {what} here")
    ttype = _var(od, comm, 2)
    if ttype is not None and not ttype.writable and _val(ttype) != 1:
        yield _err(comm, 2, f"read-only transmission type {_val(ttype)}, the backend needs 1")
    count, first, second = (_var(od, mapping, sub) for sub in (0, 1, 2))
    if count is None or first is None or second is None:
        yield _err(mapping, None, "missing, or without sub0 and room for 2 entries")
        return
    if _val(count) is None:
        yield _warn(mapping, 0, "no value (a DCF quirk): the backend writes the mapping itself")
    if count.writable and first.writable and second.writable:
        return
    want = " ".join(f"0x{v:08X}" for v in layout)
    if (_val(first), _val(second)) == layout and _val(count) in (None, 2):
        yield _warn(mapping, None, f"fixed mapping, but already the needed {want}")
        return
    have = " ".join("?" if v is None else f"0x{v:08X}" for v in map(_val, (first, second)))
    yield _err(mapping, None, f"fixed mapping {have} ({_val(count)} entries), needs {want}")


def _check_period(od: ObjectDictionary) -> Iterator[Finding]:
    """The backend sets its cycle through 0x60C2 or 0x1006; a file stating both must agree."""
    period, exponent, cycle = _var(od, 0x60C2, 1), _var(od, 0x60C2, 2), _var(od, 0x1006)
    ip_ok = period is not None and exponent is not None and period.writable and exponent.writable
    if not ip_ok and not (cycle is not None and cycle.writable):
        yield _err(0x60C2, None, "missing or read-only, and so is 0x1006: cannot set the cycle")
    if period is None or exponent is None or cycle is None:
        return
    value, power, cycle_us = _val(period), _val(exponent), _val(cycle)
    if value is None or power is None or cycle_us is None:
        return
    power = power - 256 if 127 < power < 256 else power  # an INTEGER8 written as 0xFD
    if not -128 <= power <= 127:
        yield _err(0x60C2, 2, f"exponent {power} is not an INTEGER8 (-128..127)")
        return
    if not -12 <= power <= 3:
        yield _err(0x60C2, 2, f"exponent {power}: a period of 10^{power} s is not a control cycle")
        return
    ip_us = value * 10.0 ** (power + 6)
    if math.isclose(ip_us, cycle_us, rel_tol=1e-9):
        return
    writes_both = period.writable and exponent.writable and cycle.writable
    if ip_us == 0 or cycle_us == 0:
        unset, other, us = (0x60C2, "0x1006", cycle_us) if ip_us == 0 else (0x1006, "0x60C2", ip_us)
        yield _warn(unset, None, f"0 (unset) while {other} says {us:g} µs; the backend sets both")
        return
    said = f"{ip_us:g} µs ({value}·10^{power} s), 0x1006 says {cycle_us} µs"
    if writes_both:  # both writable: the backend writes both, the defaults do not matter
        yield _warn(0x60C2, None, f"default disagrees with 0x1006 ({said}); the backend sets both")
    else:
        yield _err(0x60C2, None, f"disagrees with 0x1006 Communication cycle period: {said}")


def _check_modes(od: ObjectDictionary) -> Iterator[Finding]:
    """CSP must be supported, and the objects it runs on present, accessible and mappable."""
    modes = _var(od, 0x6502)
    if modes is None:
        yield _err(0x6502, None, "missing: cannot tell whether the drive supports CSP")
    elif (bits := _val(modes)) is None:
        yield _err(0x6502, None, "no value: cannot tell whether CSP (bit 7) is supported")
    elif not 0 <= bits <= 0xFFFFFFFF:
        yield _err(0x6502, None, f"value {bits} is not an UNSIGNED32 bit set")
    elif not bits >> CSP_BIT & 1:
        yield _err(0x6502, None, f"CSP (bit {CSP_BIT}) not set (value 0x{bits:08X})")
    for index, sub, access, mappable, why in _REQUIRED:
        var = _var(od, index, sub)
        if var is None:
            yield _err(index, sub, f"missing: {why}")
            continue
        if not (var.writable if access == "writable" else var.readable):
            yield _err(index, sub, f"access {var.access_type!r} is not {access}: {why}")
        if mappable and not var.pdo_mappable:
            yield _err(index, sub, f"not PDO-mappable: {why}")


def _check_types(od: ObjectDictionary) -> Iterator[Finding]:
    """Each object the backend maps or writes, declared with the type it uses: a
    32-bit target declared INTEGER16 would take half the value off the bus."""
    for (index, sub), want in _TYPES.items():
        var = _var(od, index, sub)
        if var is None or var.data_type == want:
            continue
        code = var.data_type if var.data_type is not None else 0
        have = TYPE_NAMES.get(code, f"type 0x{code:04X}")
        bits = _BITS[want]
        yield _err(
            index, sub, f"declared {have}, the backend uses it as {TYPE_NAMES[want]} ({bits} bits)"
        )


def check_drive_od(od: ObjectDictionary) -> list[Finding]:
    """Everything the backend needs from the drive's object dictionary, errors first."""
    found = [*_check_modes(od), *_check_types(od), *_check_period(od)]
    found += _check_pdo(od, 0x1400, 0x1600, RPDO1_LAYOUT)
    found += _check_pdo(od, 0x1800, 0x1A00, TPDO1_LAYOUT)
    found += (_warn(index, None, f"missing: {why}") for index, why in _OPTIONAL if index not in od)
    return sorted(found, key=lambda f: f.severity != "error")


def check_drive_eds(path: str | Path, node_id: int = 1) -> EdsReport:
    """Load ``path`` and check it; raises :class:`EdsError` if it cannot be loaded at all."""
    od = load_od(path, node_id)
    product = od.device_information.product_name
    return EdsReport(Path(path), node_id, product, tuple(check_drive_od(od)))
