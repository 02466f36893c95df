"""The gains JSON: defaults, errors that name the key and its range, and the round trip."""

import json
import math

import numpy_reference as ref
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sfftac_jax.gains import GainsError, SFFTACGains, gains_from_dict, gains_to_dict, load_gains

# The key list and admissible ranges of docs/metrics.md, written out here rather than read from the package.
KEYS = "k1 k2 k3 lambda1 lambda2 lambda3 gamma1 gamma2 c1 c2 c3 c4 varpi1 varpi2 sigma1 sigma2 sigma3 sigma4 u_max"
KEYS = KEYS.split()
RANGES = {key: "(0, inf)" for key in KEYS} | {
    "k1": "[1, inf)",
    "lambda1": "[1, inf)",
    "gamma1": "(0, 1)",
    "gamma2": "(1, inf)",
}
INADMISSIBLE = {key: [0.0, -1.0, math.inf, math.nan] for key in KEYS} | {
    "k1": [0.999, 0.0, -2.0],
    "lambda1": [0.5, 0.0],
    "gamma1": [1.0, 1.5, 0.0, -0.2],
    "gamma2": [1.0, 0.5, 0.0],
}


def write(tmp_path, content, name="gains.json"):
    path = tmp_path / name
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    return path


def test_keys_and_paper_defaults():
    assert list(gains_to_dict(SFFTACGains())) == KEYS
    assert gains_to_dict(SFFTACGains()) == pytest.approx(ref.PAPER_GAINS, rel=1e-15)


def test_subset_file_fills_paper_values(tmp_path):
    gains = gains_to_dict(load_gains(write(tmp_path, {"k1": 2.5, "gamma2": 1.8, "u_max": 20})))
    assert gains == pytest.approx(ref.PAPER_GAINS | {"k1": 2.5, "gamma2": 1.8, "u_max": 20.0}, rel=1e-15)
    assert gains_to_dict(load_gains(write(tmp_path, {}))) == pytest.approx(ref.PAPER_GAINS, rel=1e-15)


def test_closed_ends_of_ranges_are_admissible(tmp_path):
    gains = load_gains(write(tmp_path, {"k1": 1.0, "lambda1": 1}))
    assert float(gains.k1) == 1.0 and float(gains.lambda1) == 1.0


@pytest.mark.parametrize("key, value", [(k, v) for k, values in INADMISSIBLE.items() for v in values])
def test_inadmissible_value_names_key_and_range(tmp_path, key, value):
    # json.dumps writes inf and nan as the non-standard Infinity / NaN, which json.load accepts.
    path = write(tmp_path, {key: value})
    for load in (lambda: load_gains(path), lambda: gains_from_dict({key: value})):
        with pytest.raises(GainsError) as info:
            load()
        message = str(info.value)
        assert repr(key) in message and RANGES[key] in message, message


def test_unknown_key_is_named(tmp_path):
    with pytest.raises(GainsError, match="'lambda4'"):
        load_gains(write(tmp_path, {"k1": 2.0, "lambda4": 1.0}))


@pytest.mark.parametrize("value", ["2.0", True, None, [1.0], {"v": 1.0}])
def test_non_number_is_named(tmp_path, value):
    with pytest.raises(GainsError, match="'c3'"):
        load_gains(write(tmp_path, {"c3": value}))


@pytest.mark.parametrize("content", ['{"k1": 2.0', "k1 = 2", "", '[{"k1": 2.0}]', '"k1"'])
def test_malformed_file(tmp_path, content):
    path = write(tmp_path, content)
    with pytest.raises(GainsError) as info:
        load_gains(path)
    assert str(path) in str(info.value) and "JSON" in str(info.value)


def test_missing_file(tmp_path):
    path = tmp_path / "absent.json"
    with pytest.raises(GainsError, match="absent.json"):
        load_gains(path)


admissible = st.fixed_dictionaries(
    {key: st.floats(1e-3, 1e3) for key in KEYS}
    | {
        "k1": st.floats(1.0, 1e3),
        "lambda1": st.floats(1.0, 1e3),
        "gamma1": st.floats(1e-3, 0.999),
        "gamma2": st.floats(1.001, 10.0),
    }
)


@settings(max_examples=50, deadline=None)
@given(values=admissible)
def test_round_trip(tmp_path_factory, values):
    gains = gains_from_dict(values)
    assert gains_to_dict(gains) == values
    path = write(tmp_path_factory.mktemp("gains"), gains_to_dict(gains))
    assert gains_to_dict(load_gains(path)) == values
