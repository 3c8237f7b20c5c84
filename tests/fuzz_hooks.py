"""schemathesis hooks: every generated body and path also tried with the values that
broke the API before: huge and tiny numbers, integers beyond 64 bits, long strings
and NUL bytes. Loaded by test_api_fuzz.py through SCHEMATHESIS_HOOKS.

NaN, Infinity and 1e309 are not JSON, so schemathesis will not send them:
test_security.py sends them, raw, to every field of every body.
"""

from __future__ import annotations

from typing import Any

import schemathesis
from hypothesis import strategies as st

ODD_NUMBERS = [1e-300, -1e300, 1.7976931348623157e308, 2**64, -(2**70), -0.0]
ODD_STRINGS = ["x" * 5000, "a\x00b", "%00", "..", "é" * 300, "", " "]


def odd(value: Any) -> st.SearchStrategy[Any]:
    """The value itself, or (in its place) one of the odd ones, recursively."""
    if isinstance(value, bool) or value is None:
        return st.just(value)
    if isinstance(value, (int, float)):
        return st.sampled_from([value, *ODD_NUMBERS])
    if isinstance(value, str):
        return st.sampled_from([value, *ODD_STRINGS])
    if isinstance(value, dict):
        return st.fixed_dictionaries({k: odd(v) for k, v in value.items()})
    if isinstance(value, list):
        return st.tuples(*(odd(v) for v in value)).map(list)
    return st.just(value)


@schemathesis.hook
def flatmap_body(context: Any, body: Any) -> st.SearchStrategy[Any]:
    return odd(body)


@schemathesis.hook
def flatmap_path_parameters(context: Any, path_parameters: Any) -> st.SearchStrategy[Any]:
    return odd(path_parameters)
