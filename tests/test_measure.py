"""hhpe.pipeline.measure: the one percentile summary and machine description every benchmark reports."""

from __future__ import annotations

import numpy as np
import pytest

from hhpe.pipeline.measure import PERCENTILE_KEYS, machine, machine_line, percentiles_ms


def test_percentiles_of_a_known_series():
    # 1, 2, ..., 100 ms: numpy's linear interpolation puts the q-th percentile at 1 + 0.99 q.
    p = percentiles_ms(np.arange(1.0, 101.0))
    assert tuple(p) == PERCENTILE_KEYS
    assert p == {"n": 100, "p50_ms": 50.5, "p90_ms": 90.1, "p99_ms": 99.01, "max_ms": 100.0, "mean_ms": 50.5}
    # Order does not matter, and a generator works as well as an array.
    assert percentiles_ms(x for x in np.arange(100.0, 0.0, -1.0)) == p


def test_percentiles_round_to_microseconds_and_say_nothing_of_an_empty_series():
    assert percentiles_ms([0.12345, 0.12345]) == {"n": 2, "p50_ms": 0.123, "p90_ms": 0.123, "p99_ms": 0.123,
                                                  "max_ms": 0.123, "mean_ms": 0.123}
    empty = percentiles_ms([])
    assert tuple(empty) == PERCENTILE_KEYS and empty["n"] == 0
    assert all(empty[k] is None for k in PERCENTILE_KEYS[1:])
    # A (repeats, frames) table of times counts every entry.
    assert percentiles_ms(np.ones((3, 4)))["n"] == 12


def test_machine_names_cpu_cores_and_the_int8_instruction_sets():
    m = machine()
    assert m["cores"] >= 1 and m["cpu"] and m["python"].count(".") == 2
    assert m["isa"] is None or set(m["isa"]) == {"avx2", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8"}
    line = machine_line(m)
    assert f"{m['cores']} cores" in line and f"Python {m['python']}" in line
    assert ("VNNI" in line) == (m["isa"] is not None)
    vnni = {**m, "isa": dict.fromkeys(m["isa"] or ("avx2", "avx512_vnni"), False) | {"avx512_vnni": True}}
    assert ", VNNI," in machine_line(vnni)


@pytest.mark.parametrize("isa", [None, {"avx2": True, "avx512f": False, "avx512_vnni": False, "avx_vnni": False,
                                        "amx_int8": False}])
def test_machine_line_without_vnni_says_so_only_where_it_knows(isa):
    m = {"cpu": "cpu", "cores": 2, "machine": "x86_64", "system": "Linux", "isa": isa, "python": "3.11.0",
         "onnxruntime": "1.32.0", "load_average": [1.0, 1.0, 1.0]}
    assert ("no VNNI" in machine_line(m)) == (isa is not None)
