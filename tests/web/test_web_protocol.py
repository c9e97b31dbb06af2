"""The panel's JavaScript against the server's definitions, without a browser.

- ``web/js/core/protocol.js`` (evaluated in node) holds the stream-frame header as one table;
  it must equal the server's ``struct`` (``server.protocol.frames.STREAM_HEADER``, ``STREAM_MAGIC``), and its
  reader must decode a header the server packed.  Its list of stream-computed signals must
  be the server's (``Streamer.DERIVED``), and its catalogue built from ``GET /api/signals``.
- ``web/js/panels/*.js`` import only ``../core/``; core imports only core (and the uPlot URL,
  in ``core/uplot.js`` alone); so ``main.js`` is the only place that wires panels together.
"""

from __future__ import annotations

import base64
import json
import re
import shutil
import struct
import subprocess
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from fastapi.testclient import TestClient

from server.api.app import create_app
from server.api.stream import Streamer
from server.protocol.frames import STREAM_HEADER as _HEADER
from server.protocol.frames import STREAM_HEADER_FIELDS, STREAM_MAGIC
from server.protocol.layout import RECORD_FIELDS

REPO = Path(__file__).resolve().parents[2]
WEB = REPO / "web"
JS = WEB / "js"
PROTOCOL_JS = JS / "core" / "protocol.js"
UPLOT_URL = "/vendor/uplot/uPlot.esm.js"

#: struct codes of the header -> the protocol.js type of the same size and meaning
STRUCT_TO_JS = {"I": "u32", "Q": "u64"}

_NODE_SCRIPT = r"""
const [src, input] = process.argv.slice(1);
const m = await import("data:text/javascript;base64," + src);
const args = JSON.parse(input);
const header = Buffer.from(args.header_hex, "hex");
const dv = new DataView(header.buffer, header.byteOffset, header.byteLength);
const out = {
  FRAME_HEADER: m.FRAME_HEADER, FRAME_MAGIC: m.FRAME_MAGIC, FRAME_HEADER_BYTES: m.FRAME_HEADER_BYTES,
  FRAME_LITTLE_ENDIAN: m.FRAME_LITTLE_ENDIAN, TYPE_BYTES: m.TYPE_BYTES, STREAM_DERIVED: m.STREAM_DERIVED,
  decoded: m.readHeader(dv),
  catalogue: Object.fromEntries(m.signalCatalogue(args.signals)),
};
process.stdout.write(JSON.stringify(out));
"""

#: a header with a distinct value in every field, u64 values above 2**32
SAMPLE = {"magic": STREAM_MAGIC, "n_signals": 3, "n_buckets": 1000, "ticks_per_bucket": 7,
          "seq_last": 2**40 + 11, "lost": 2**33 + 5}


def _server_signals(tmp_path: Path) -> list[dict[str, str]]:
    """The answer of GET /api/signals (the route needs no control process)."""
    app = create_app(SimpleNamespace(listeners=[]), recordings_dir=tmp_path, web_dir=tmp_path / "no-web")
    res = TestClient(app).get("/api/signals")
    assert res.status_code == 200, res.text
    return res.json()


@pytest.fixture(scope="module")
def js(tmp_path_factory):
    """protocol.js evaluated in node, with a header packed by the server decoded by it."""
    node = shutil.which("node")
    if node is None:
        pytest.skip("node not found (apt-get install -y nodejs)")
    # pack in the order the server does (Streamer.frame): magic, S, B, ticks/bucket, seq, lost
    header = _HEADER.pack(*SAMPLE.values())
    signals = _server_signals(tmp_path_factory.mktemp("signals"))
    src = base64.b64encode(PROTOCOL_JS.read_bytes()).decode()
    arg = json.dumps({"header_hex": header.hex(), "signals": signals})
    run = subprocess.run([node, "--input-type=module", "-e", _NODE_SCRIPT, src, arg],
                         capture_output=True, text=True, timeout=30)
    assert run.returncode == 0, f"node failed on {PROTOCOL_JS}:\n{run.stderr}"
    out = json.loads(run.stdout)
    out["server_signals"] = signals
    return out


def _struct_fields(st: struct.Struct) -> tuple[str, list[tuple[int, int, str]]]:
    """Byte order and [(offset, size, code)] of a struct without padding ("<", "=" or ">")."""
    order, body = st.format[0], st.format[1:]
    assert order in "<>=!", f"{st.format}: give the byte order explicitly"
    fields, off = [], 0
    for count, code in re.findall(r"(\d*)([a-zA-Z?])", body):
        n = int(count or 1)
        reps = [(n, code)] if code in "sp" else [(1, code)] * n
        for k, c in reps:
            size = struct.calcsize(order + (f"{k}{c}" if c in "sp" else c))
            fields.append((off, size, f"{k}{c}" if c in "sp" else c))
            off += size
    assert off == st.size
    return order, fields


def test_frame_header_table_equals_server_struct(js):
    """test that protocol.js FRAME_HEADER has the server's fields: same count, offsets, sizes,
    types and byte order, the same total size, and the magic of the same four bytes."""
    order, fields = _struct_fields(_HEADER)
    table = js["FRAME_HEADER"]
    assert order == "<" and js["FRAME_LITTLE_ENDIAN"] is True
    assert js["FRAME_HEADER_BYTES"] == _HEADER.size
    assert len(table) == len(fields), f"JS {[f['name'] for f in table]} vs struct {_HEADER.format}"
    for f, (off, size, code) in zip(table, fields):
        assert f["offset"] == off, f"{f['name']}: offset {f['offset']} != {off} ({_HEADER.format})"
        assert js["TYPE_BYTES"][f["type"]] == size, f"{f['name']}: {f['type']} is not {size} bytes"
        if code.endswith("s"):   # the magic: bytes on the server, one u32 in the browser
            assert f["name"] == "magic" and f["type"] == "u32" and size == len(STREAM_MAGIC) == 4
        else:
            assert f["type"] == STRUCT_TO_JS[code], f"{f['name']}: {f['type']} vs struct code {code}"
    assert js["FRAME_MAGIC"] == int.from_bytes(STREAM_MAGIC, "little")
    assert [f["name"] for f in table] == [name for name, _ in STREAM_HEADER_FIELDS] == list(SAMPLE)


def test_js_reads_a_header_the_server_packed(js):
    """test that protocol.js readHeader decodes every field of a header packed with the
    server's struct (u64 fields above 2**32 included) to the values packed."""
    want = {**SAMPLE, "magic": js["FRAME_MAGIC"]}
    assert js["decoded"] == want


def test_stream_derived_signals_equal_server(js):
    """test that protocol.js STREAM_DERIVED names the signals the server's stream computes,
    each as the difference of the two record fields the server subtracts."""
    derived = js["STREAM_DERIVED"]
    assert set(derived) == set(Streamer.DERIVED)
    names = {f.name for f in RECORD_FIELDS}
    rng = np.random.default_rng(0)
    recs = {n: rng.standard_normal(8) for n in names}
    for name, (a, b) in derived.items():
        assert a in names and b in names, f"{name}: {a}, {b} must be record fields"
        np.testing.assert_array_equal(Streamer.DERIVED[name](recs), recs[a] - recs[b], err_msg=name)


def test_catalogue_is_built_from_api_signals(js):
    """test that signalCatalogue keeps every field of GET /api/signals with the server's unit
    and meaning, and gives each stream-computed signal the unit of its operands."""
    cat = js["catalogue"]
    for f in js["server_signals"]:
        assert cat[f["name"]] == {**f, "derived": False}
    for name, (a, b) in js["STREAM_DERIVED"].items():
        assert cat[name]["derived"] is True
        assert cat[name]["unit"] == cat[a]["unit"] == cat[b]["unit"]
    assert set(cat) == {f["name"] for f in js["server_signals"]} | set(js["STREAM_DERIVED"])


def test_plotted_signals_exist_on_the_server(js):
    """test that every signal named in panels/plots.js is one the server streams (a field of
    GET /api/signals or a stream-computed one) or computed in the browser from one."""
    src = (JS / "panels" / "plots.js").read_text()
    plots = src[src.index("export const PLOTS"):src.index("export const BROWSER_SIGNALS")]
    browser = src[src.index("export const BROWSER_SIGNALS"):src.index("export const PREFER_TRUTH")]
    truth = src[src.index("export const PREFER_TRUTH"):src.index("export function plotSignals")]
    known = set(js["catalogue"])
    local = dict(re.findall(r'(\w+):\s*\{\s*from:\s*"(\w+)"', browser))
    plotted = re.findall(r'\bname:\s*"(\w+)"', plots)
    assert len(plotted) >= 10 and local, "plots.js no longer has the shape this test reads"
    for name in plotted:
        assert name in known or local.get(name) in known, f"plots.js plots {name}, unknown to the server"
    for name, src_name in re.findall(r'(\w+):\s*"(\w+)"', truth):
        assert name in known and src_name in known


# -- imports --------------------------------------------------------------------------------

_STATIC = re.compile(
    r"""^[ \t]*(?:import|export)\b(?:[\s\w$*{},]*?\bfrom)?\s*(["'])([^"'\n]+)\1""", re.M)
_DYNAMIC = re.compile(r"""\bimport\s*\(\s*([^)]*)\)""")
_IMPORT_LINE = re.compile(r"^[ \t]*import\b", re.M)


def imports_of(src: str) -> list[str]:
    """Module specifiers of every import (static, re-export, dynamic) in an ES module source;
    fails on an import it cannot read (a computed dynamic import, an odd form)."""
    # comments out, strings kept (a specifier is a string; "//" inside strings is rare here)
    src = re.sub(r"/\*.*?\*/", "", src, flags=re.S)
    src = re.sub(r"(?m)^[ \t]*//.*$", "", src)
    static = [m.group(2) for m in _STATIC.finditer(src)]
    dynamic = []
    for m in _DYNAMIC.finditer(src):
        lit = re.fullmatch(r"""\s*(["'`])([^"'`$]+)\1\s*""", m.group(1))
        assert lit, f"computed dynamic import({m.group(1)}): cannot check where it points"
        dynamic.append(lit.group(2))
    n_import_statements = len(_IMPORT_LINE.findall(src)) - len(re.findall(r"(?m)^[ \t]*import\s*\(", src))
    n_static_imports = len([m for m in _STATIC.finditer(src) if m.group(0).lstrip().startswith("import")])
    assert n_import_statements == n_static_imports, "an import statement this test cannot read"
    return static + dynamic


def test_import_parser_sees_every_form():
    """test that the import reader finds default, named, namespace, side-effect, multi-line,
    re-export and dynamic imports (so the layering tests below cannot pass vacuously)."""
    src = '''// import { no } from "./commented.js";
import a from "./a.js";
import { b, c as d } from '../b.js';
import * as e from "/e.js";
import "./side.js";
import {
  f,
  g,
} from "./multi.js";
export { h } from "./re.js";
export * from "./star.js";
const lazy = () => import("./lazy.js");
'''
    assert imports_of(src) == ["./a.js", "../b.js", "/e.js", "./side.js", "./multi.js", "./re.js",
                               "./star.js", "./lazy.js"]
    with pytest.raises(AssertionError):
        imports_of("const m = await import(name);")


def _js_files(folder: Path) -> list[Path]:
    files = sorted(folder.glob("*.js"))
    assert files, f"no modules in {folder}"
    return files


def test_panels_import_only_core():
    """test that every import in web/js/panels/*.js points into ../core/ (no panel imports
    another panel, main.js or a URL), and that the file it names exists."""
    for path in _js_files(JS / "panels"):
        for spec in imports_of(path.read_text()):
            assert spec.startswith("../core/"), f"{path.relative_to(REPO)} imports {spec!r}: panels import core only"
            assert (path.parent / spec).resolve().is_file(), f"{path.relative_to(REPO)}: {spec} does not exist"


def test_core_imports_only_core():
    """test that web/js/core/*.js imports only core modules (so core never depends on a panel
    or on main.js), the uPlot URL only from core/uplot.js, and protocol.js nothing at all."""
    for path in _js_files(JS / "core"):
        specs = imports_of(path.read_text())
        if path.name == "protocol.js":
            assert specs == [], "protocol.js must stay import-free (tests evaluate it in node)"
        for spec in specs:
            if spec == UPLOT_URL:
                assert path.name == "uplot.js", f"{path.name} imports uPlot directly; use ./uplot.js"
                continue
            assert re.fullmatch(r"\./[\w-]+\.js", spec), f"core/{path.name} imports {spec!r}: core imports core only"
            assert (path.parent / spec).is_file(), f"core/{path.name}: {spec} does not exist"


def test_main_wires_core_and_panels():
    """test that main.js (the page's only script) imports only core and panel modules that
    exist, and every panel (nothing else imports panels, so it is the only wiring place)."""
    html = (WEB / "index.html").read_text()
    scripts = re.findall(r'<script[^>]*\bsrc="([^"]+)"', html)
    assert scripts == ["/js/main.js"]
    specs = imports_of((JS / "main.js").read_text())
    for spec in specs:
        assert re.fullmatch(r"\./(core|panels)/[\w-]+\.js", spec), f"main.js imports {spec!r}"
        assert (JS / spec).is_file(), f"main.js: {spec} does not exist"
    panels = {f"./panels/{p.name}" for p in _js_files(JS / "panels")}
    assert panels <= set(specs), f"panels main.js does not wire: {sorted(panels - set(specs))}"
