"""Default options leave the simulator's traces bit for bit as they were: sha256 digests
of the reference and fast engines' traces (every preset and scenario, 4 s; the
centralized scheme on two presets), recorded before topologies, relays, mixed-rate
analysis and hand prediction were added."""

from __future__ import annotations

import hashlib

import pytest

from cohaptic.engine import load_session
from cohaptic.engine.fast.run import run_scenario as fast_run_scenario
from cohaptic.engine.simulator import run_scenario

DURATION_S = 4.0

# "preset/scheme (empty: the preset's own)/scenario" -> sha256 of the trace's rows
DIGESTS = {
    "two-user-no-prediction//push-together": "4ea908ab3ee13b1010c2de7b9fb3dace695c82aa615f5000f0562b7a0d291387",
    "two-user-no-prediction//push-to-wall": "7e334f404a8010de355da99855976c1b159c0bb58058e7c4e46a57eb80994c06",
    "two-user-no-prediction//single-push": "785e221aaae600bf9fd096522f9e9b2be9e29d9600e8f5905e479c95a05fbdc5",
    "two-user-no-prediction//hands-off": "b5689c1a826dd685074d906324b0b10ad5b86b93ee7d8f89a2c044a461754ffe",
    "two-user-prediction//push-together": "a775ac027f5b8a51f7d7e549b3be9f6d61a666957fd7a1b11dc5998cbfa30770",
    "two-user-prediction//push-to-wall": "d30837c9447570d8d8def87732cfdf9d5f595340e31231c2a570d273a2b67492",
    "two-user-prediction//single-push": "66a7340ec03e221178aa16eae144335a7ac60d2a5589e3cba48b375def40c3a4",
    "two-user-prediction//hands-off": "eaab0895cb9b6f2794d87599f42b919c83491a239e9819f9e7ef91dbc1177ceb",
    "two-user-ff-prediction//push-together": "6c872860a4f742bdcdda7a3e056d5e3013c347a5b4f169f9c51085030205668b",
    "two-user-ff-prediction//push-to-wall": "43f55f45cdd8fbcf9d70f03e9b1ac12fb0dc1e00183a9dc1eee36a6659dda1b1",
    "two-user-ff-prediction//single-push": "dac540df3de3b6505815f9153e842c40b060a048ab9b9715540d0c0870303733",
    "two-user-ff-prediction//hands-off": "a97964434d5c7d2179d1c84778ec468331b98dec904258e0b67c36e067555833",
    "three-user//push-together": "2bf8251f92c3282784ca9f9cab97e27ba5aa87a05b10e35703c3f63458467048",
    "three-user//push-to-wall": "5ba175f5919e4b380871ea0c0e48b53491f112f41a489798122abcda59bcd41a",
    "three-user//single-push": "0f12cc173707507eb0601afcf9fe221a96b70ddbfb40698911e8745bed29a49f",
    "three-user//hands-off": "42839eb9e0997c1c641c8338ede78803b90b83387cf41db152b9546b8f326f58",
    "three-user/centralized/push-together": "70e591219ffe0ed71182528c4a4fbcc68b02f631eb517c63003eadbd11264e2f",
    "three-user/centralized/push-to-wall": "0c9fb917cb7b885b8ac8ae89a9510ba382fe18a14eb8fd557d5a226af3dab1cf",
    "three-user/centralized/single-push": "4cadbcf689b9a9287985a0db6efd0976f0e7e6a8f7b21ab169bdf191db4c99ce",
    "three-user/centralized/hands-off": "b26e58e7017bb67e5e028c40c41f99c24c048fba0a06ec04b8b9499341a2dbb7",
    "two-user-no-prediction/centralized/push-together": "395434eda09e9814058b02816f5c460cf594ce1d7141e464dfe47faf467b4a7b",
    "two-user-no-prediction/centralized/push-to-wall": "dc8d904bb5b84ba7fa7bbba4e72e2b2c6ff5689009f8bc234c37ca2183dc61ed",
    "two-user-no-prediction/centralized/single-push": "1041c8de9c804ff204539d6fdbdd9128ef7b90581623ac113aa0bda85321fc7d",
    "two-user-no-prediction/centralized/hands-off": "598860f17339db05b49c469ec8073dc9708873dd1e73d646ad35b8a07884be77",
}


def _session(key: str):
    preset, scheme, _ = key.split("/")
    s = load_session(preset)
    return s.with_scheme(scheme) if scheme else s


def _digest(result) -> str:
    return hashlib.sha256(result.trace.data[: result.trace.rows].tobytes()).hexdigest()


@pytest.mark.parametrize("key", sorted(DIGESTS))
def test_reference_trace_is_unchanged(key):
    result = run_scenario(_session(key), key.split("/")[2], duration_s=DURATION_S)
    assert _digest(result) == DIGESTS[key]


@pytest.mark.parametrize("key", [k for k in sorted(DIGESTS) if k.endswith("push-together")])
def test_fast_trace_is_unchanged(key):
    result, note = fast_run_scenario(_session(key), "push-together", duration_s=DURATION_S)
    assert note == ""
    assert _digest(result) == DIGESTS[key]
