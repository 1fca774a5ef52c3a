"""The compiled PDO codecs against the ``canopen`` library's own PDO encoding (its PdoMap and
PdoVariable packing, from the same EDS), byte for byte over random values: the example bench's
PDOs and the vendor-style node's."""

import shutil
from pathlib import Path

import canopen
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hilctl.drivers.canopen.codec import pdo_codec
from hilctl.drivers.canopen.plan import Pdo
from hilctl.drivers.config import load_rig_config

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "docs" / "examples" / "bench-canopen.toml"


@pytest.fixture(scope="module")
def vendor_pdos(tmp_path_factory):
    """The vendor-style node's PDOs, each with the library's map of it."""
    folder = tmp_path_factory.mktemp("vendor")
    shutil.copy(ROOT / "tests" / "data" / "vendor-io.eds", folder / "vendor-io.eds")
    shutil.copytree(ROOT / "docs" / "examples" / "eds", folder / "eds")
    text = EXAMPLE.read_text().replace('eds = "eds/generic-cia401-io.eds"',
                                       'eds = "vendor-io.eds"')
    for old, new in (("0x6401:01", "0x2100:01"), ("0x6200:01", "0x2200:01"),
                     ("0x6411:01", "0x2110:01")):
        text = text.replace(old, new)
    (folder / "bench.toml").write_text(text)
    plan = load_rig_config(folder / "bench.toml").canopen_plan()
    return [(pdo, _library_map(pdo, plan.node("io").eds)) for pdo in plan.pdos_of("io")]


_EXAMPLE_PLAN = load_rig_config(EXAMPLE).canopen_plan()
PDOS = [(f"example {p.node} {p.name}", p, _EXAMPLE_PLAN.node(p.node).eds)
        for p in _EXAMPLE_PLAN.pdos]
_MAPS: dict[str, object] = {}


def _library_map(pdo: Pdo, eds: str):
    """The canopen library's map of ``pdo`` on a node built from its EDS."""
    node = canopen.RemoteNode(pdo.node_id, eds)
    pdo_map = (node.rpdo if pdo.receive else node.tpdo)[pdo.number]
    pdo_map.clear()
    for entry in pdo.entries:
        pdo_map.add_variable(entry.address.index, entry.address.subindex)
    return pdo_map


def _values(pdo: Pdo):
    codec = pdo_codec(pdo)
    return st.tuples(*(st.integers(lo, hi) for lo, hi in codec.ranges))


@pytest.mark.parametrize(("name", "pdo", "eds"), PDOS, ids=[name for name, _, _ in PDOS])
@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_codec_matches_the_canopen_library_byte_for_byte(name, pdo, eds, data):
    values = data.draw(_values(pdo))
    codec = pdo_codec(pdo)
    library = _MAPS.get(name) or _MAPS.setdefault(name, _library_map(pdo, eds))
    for variable, value in zip(library, values, strict=True):
        variable.raw = value
    assert codec.encode(*values) == bytes(library.data)
    assert codec.length == len(library.data) == pdo.length
    assert codec.cob_id == library.predefined_cob_id
    # and back: the library decodes our bytes to the same values
    library.data = bytearray(codec.encode(*values))
    assert tuple(variable.raw for variable in library) == codec.decode(bytes(library.data))
    assert codec.decode(codec.encode(*values)) == values


@settings(max_examples=100, deadline=None)
@given(data=st.data())
def test_the_vendor_nodes_codecs_match_the_library_too(vendor_pdos, data):
    assert [str(e.address) for pdo, _ in vendor_pdos for e in pdo.entries] == [
        "0x2200:01", "0x2110:01", "0x2100:01"]
    for pdo, library in vendor_pdos:
        values = data.draw(_values(pdo))
        for variable, value in zip(library, values, strict=True):
            variable.raw = value
        assert pdo_codec(pdo).encode(*values) == bytes(library.data)
