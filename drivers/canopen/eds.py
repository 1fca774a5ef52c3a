"""A node's EDS: loaded with the ``canopen`` library, asked for the objects a rig file names.

Every question returns the problem as a sentence instead of raising, so that a rig file's
checks can list every problem of the file at once.
"""

from __future__ import annotations

import configparser
from pathlib import Path

import canopen
from canopen.objectdictionary import ObjectDictionary, ODArray, ODRecord, ODVariable

from hilctl.drivers.canopen.objects import PDO_TYPES, Address


def load_eds(path: str, node_id: int) -> ObjectDictionary:
    """The object dictionary of the EDS at ``path``; OSError or ValueError with the reason."""
    if not Path(path).is_file():
        raise ValueError("no such file")
    try:
        return canopen.import_od(path, node_id)
    except (configparser.Error, UnicodeDecodeError, KeyError) as exc:
        raise ValueError(f"not an EDS the canopen library reads ({type(exc).__name__}: "
                         f"{exc})") from None


def find(od: ObjectDictionary, address: Address) -> ODVariable | None:
    """The variable at ``address`` (sub-index 0 of a plain variable), or None."""
    if address.index not in od:
        return None
    entry = od[address.index]
    if isinstance(entry, ODRecord | ODArray):
        return entry.get(address.subindex)
    return entry if address.subindex == 0 else None


def mappable_problem(var: ODVariable | None, address: Address, writes: bool) -> str | None:
    """Why ``address`` cannot go in a PDO in the given direction, or None if it can."""
    if var is None:
        return f"no object {address} in the EDS"
    if var.data_type is None or var.data_type not in PDO_TYPES:
        return f"{address} ({var.name}) is not an 8-, 16- or 32-bit integer"
    if not var.pdo_mappable:
        return f"{address} ({var.name}) is not PDO-mappable (PDOMapping=0 in the EDS)"
    if writes and not var.writable:
        return f"{address} ({var.name}) is read-only ({var.access_type}); this signal writes it"
    if not writes and not var.readable:
        return f"{address} ({var.name}) is write-only ({var.access_type}); this signal reads it"
    return None


def default_int(var: ODVariable | None) -> int | None:
    """The EDS's default value of an integer object, or None when it has none."""
    value = None if var is None else var.default
    return value if isinstance(value, int) else None
