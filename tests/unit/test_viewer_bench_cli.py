"""``bench.bench_viewer``'s arguments: ``--frames`` is an integer 1 .. 1e6, anything else
is a usage error (argparse's exit 2 with a message), before anything is measured."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))   # bench/ is not installed
from bench.bench_viewer import MAX_FRAMES, frame_count, main


@pytest.mark.parametrize("text, n", [("1", 1), ("2000", 2000), (str(MAX_FRAMES), MAX_FRAMES)])
def test_frames_takes_an_integer_from_one_to_a_million(text, n):
    assert frame_count(text) == n


@pytest.mark.parametrize("bad", ["0", "-3", "2.5", "1e3", "ten", "", " ", str(MAX_FRAMES + 1)])
def test_any_other_frames_is_a_usage_error(bad, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--frame-cost", "--frames", bad])
    assert exc.value.code == 2
    assert "--frames" in capsys.readouterr().err
