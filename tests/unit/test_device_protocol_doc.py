"""docs/device-protocol.md is the reference a client is written from: its examples must
be what the site accepts and sends, and its tables must name every rejection reason and
close reason the site uses."""

from __future__ import annotations

import json
import re
from pathlib import Path

from cohaptic.devices import ws_protocol
from cohaptic.devices.ws_protocol import Hello, Sample, Welcome, parse_device_message, parse_site_message

ROOT = Path(__file__).resolve().parents[2]
DOC = (ROOT / "docs" / "device-protocol.md").read_text()


def _examples() -> list[dict]:
    out = []
    for block in re.findall(r"```json\n(.*?)```", DOC, re.S):
        text = block.strip()
        # a block holds one object, or one per line (an object may wrap onto a second line)
        objs, buf = [], ""
        for line in text.splitlines():
            buf += line
            try:
                objs.append(json.loads(buf))
                buf = ""
            except json.JSONDecodeError:
                continue
        assert not buf, f"unparsable example: {buf!r}"
        out += objs
    return out


def test_every_example_is_what_the_site_parses():
    kinds = {}
    for obj in _examples():
        text = json.dumps(obj)
        msg = (parse_device_message if obj["type"] in ("hello", "sample") else parse_site_message)(text)
        kinds.setdefault(type(msg), 0)
        kinds[type(msg)] += 1
    assert {Hello, Sample, Welcome} <= set(kinds), kinds


def test_every_rejection_reason_is_documented():
    table = DOC[DOC.index("## Rejected frames"):DOC.index("## Versioning")]
    for reason in ws_protocol.REJECT_REASONS:
        assert f"| `{reason}` |" in table, reason


def test_every_close_reason_of_the_endpoint_is_documented():
    src = (ROOT / "server" / "site" / "api" / "device_endpoint.py").read_text()
    reasons = re.findall(r'reason=f?"([^"{]+)', src)
    assert len(reasons) >= 5
    table = DOC[DOC.index("## Closing"):DOC.index("## Rejected frames")]
    for r in reasons:
        assert r.strip() in table, r
    assert "| 1008 |" in table and "| 1013 |" in table
    assert str(ws_protocol.MAX_FRAME_BYTES) in DOC
