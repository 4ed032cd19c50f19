"""JSON Lines loaders: round trips and clear file:line errors on malformed input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pinnet.evaluation import (
    LoopResult,
    PairResult,
    loop_results_to_arrays,
    pair_results_to_arrays,
    read_loop_results,
    read_pair_results,
    write_loop_results,
    write_pair_results,
)

T_ROW = [1.0, 0, 0, 2.0, 0, 1.0, 0, 3.0, 0, 0, 1.0, 4.0, 0, 0, 0, 1.0]


def _write(tmp_path: Path, lines: list[str]) -> Path:
    p = tmp_path / "r.jsonl"
    p.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return p


def test_loop_results_round_trip(tmp_path):
    T = np.array(T_ROW).reshape(4, 4)
    rs = [LoopResult(0, None, np.inf), LoopResult(51, 0, 0.25, T), LoopResult(52, 1, 0.5)]
    back = read_loop_results(write_loop_results(tmp_path / "loops.jsonl", rs))
    assert [(r.query, r.match, r.distance) for r in back] == [(0, None, np.inf), (51, 0, 0.25), (52, 1, 0.5)]
    np.testing.assert_array_equal(back[1].T, T)
    assert back[0].T is None and back[2].T is None
    # Strict JSON on disk: no Infinity token.
    assert json.loads((tmp_path / "loops.jsonl").read_text().splitlines()[0])["distance"] is None
    q, m, d = loop_results_to_arrays(back)
    np.testing.assert_array_equal(m, [-1, 0, 1])
    assert np.isinf(d[0])


def test_loop_results_accept_missing_T_and_blank_lines(tmp_path):
    p = _write(tmp_path, ['{"query": 3, "match": 1, "distance": 0.1}', "", '{"query": 4, "match": null, "distance": null}'])
    rs = read_loop_results(p)
    assert len(rs) == 2 and rs[0].T is None and rs[1].match is None


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ('{"query": 3, "match": 1, "distance": 0.1', "invalid JSON"),
        ('[1, 2, 3]', "expected a JSON object"),
        ('{"match": 1, "distance": 0.1}', "missing field 'query'"),
        ('{"query": 3, "distance": 0.1}', "missing field 'match'"),
        ('{"query": 3, "match": 1}', "missing field 'distance'"),
        ('{"query": "3", "match": 1, "distance": 0.1}', "'query' must be an integer"),
        ('{"query": 3, "match": true, "distance": 0.1}', "'match' must be an integer or null"),
        ('{"query": -1, "match": 1, "distance": 0.1}', "must be >= 0"),
        ('{"query": 3, "match": 1, "distance": null}', "'distance' is null but 'match' is set"),
        ('{"query": 3, "match": 1, "distance": NaN}', "'distance' is NaN"),
        ('{"query": 3, "match": 1, "distance": 0.1, "T": [1, 2, 3]}', "16 numbers"),
        ('{"query": 3, "match": 1, "distance": 0.1, "T": ' + json.dumps(T_ROW[:12] + [1, 0, 0, 0]) + "}",
         "last row must be"),
    ],
)
def test_malformed_loop_line_names_file_and_line(tmp_path, line, message):
    p = _write(tmp_path, ['{"query": 0, "match": null, "distance": null}', line])
    with pytest.raises(ValueError, match=message) as info:
        read_loop_results(p)
    assert f"{p}:2:" in str(info.value)


def test_duplicate_query_is_rejected_with_both_lines(tmp_path):
    p = _write(tmp_path, ['{"query": 5, "match": null, "distance": null}'] * 2)
    with pytest.raises(ValueError, match=r"r.jsonl:2: query 5 already given on line 1"):
        read_loop_results(p)


def test_pair_results_round_trip_keeps_extra_fields(tmp_path):
    T = np.array(T_ROW).reshape(4, 4)
    rs = [PairResult(10, 2, T, {"inlier_ratio": 0.8}), PairResult(11, 3, np.eye(4))]
    back = read_pair_results(write_pair_results(tmp_path / "pairs.jsonl", rs))
    assert back[0].extra == {"inlier_ratio": 0.8} and back[1].extra == {}
    s, t, Ts = pair_results_to_arrays(back)
    np.testing.assert_array_equal(s, [10, 11])
    np.testing.assert_array_equal(Ts[0], T)


def test_pair_result_requires_T(tmp_path):
    p = _write(tmp_path, ['{"source": 1, "target": 0, "T": null}'])
    with pytest.raises(ValueError, match=r"r.jsonl:1: field 'T' must be a list of 16 numbers"):
        read_pair_results(p)


def test_pair_extra_fields_cannot_overwrite_contract_fields(tmp_path):
    with pytest.raises(ValueError, match="may not redefine"):
        write_pair_results(tmp_path / "p.jsonl", [PairResult(1, 0, np.eye(4), {"source": 5})])
