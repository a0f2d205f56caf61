"""``drivemamba loadtest`` against a real server process on 127.0.0.1 (the test variant)."""

from __future__ import annotations

import csv
import json

import pytest

from drivemamba.cli import main
from drivemamba.clients.loadtest import parse_range


@pytest.fixture(scope="module")
def server(tmp_path_factory, running_server):
    flags = {"--variant": "test", "--seed": "0", "--threads": "1", "--token": "t0k", "--warmup-frames": "1"}
    with running_server(tmp_path_factory.mktemp("server"), flags) as (base, _):
        yield base


def test_parse_range_is_perf_analyzers():
    assert parse_range("3") == [3]
    assert parse_range("1:4") == [1, 2, 3, 4]
    assert parse_range("1:8:3") == [1, 4, 7]
    for bad in ("0:2", "4:1", "1:2:3:4", "a"):
        with pytest.raises(ValueError):
            parse_range(bad)


def test_loadtest_serves_frames_and_writes_json_and_csv(server, tmp_path, capsys):
    out_json, out_csv = tmp_path / "load.json", tmp_path / "load.csv"
    argv = ["loadtest", "--server", server, "--token", "t0k", "--streams", "2", "--concurrency", "1:2:1"]
    argv += ["--duration", "4", "--warmup", "1", "--json", str(out_json), "--csv", str(out_csv), "--quiet"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "frames/s" in printed and "p99" in printed
    body = json.loads(out_json.read_text())
    assert body["model"]["name"] == "test-random-0"
    assert [level["concurrency"] for level in body["levels"]] == [1, 2]
    for level in body["levels"]:
        assert level["frames"] > 0 and level["errors"] == {}
        assert level["fps"] == pytest.approx(level["frames"] / level["duration_s"])
        lat = level["latency_ms"]
        assert 0 < lat["p50"] <= lat["p90"] <= lat["p95"] <= lat["p99"] <= lat["max"]
        assert lat["mean"] <= lat["max"] and lat["std"] >= 0
        server_ms = level["server_ms"]
        assert 0 < server_ms["inference"] <= server_ms["total"] < lat["max"]
        assert level["client_overhead_ms"] > 0  # the HTTP exchange costs something beyond the server's own total
        assert 1 <= level["batch_size"] <= 2
    rows = list(csv.DictReader(out_csv.open()))
    assert [int(r["concurrency"]) for r in rows] == [1, 2]
    assert all(int(r["frames"]) > 0 and r["errors"] == "0" for r in rows)
    assert float(rows[0]["latency_p50_ms"]) == pytest.approx(body["levels"][0]["latency_ms"]["p50"], abs=1e-3)


def test_a_wrong_token_stops_the_run_with_a_message_not_a_traceback(server, capsys):
    argv = ["loadtest", "--server", server, "--token", "wrong", "--concurrency", "1", "--duration", "1", "--quiet"]
    assert main(argv) == 2
    assert "401" in capsys.readouterr().err


def test_refused_frames_are_counted_as_errors_by_status(server, tmp_path, capsys):
    # a score threshold above 1 is refused by the server (422) for every frame, before it runs
    out_json, out_csv = tmp_path / "load.json", tmp_path / "load.csv"
    argv = ["loadtest", "--server", server, "--token", "t0k", "--streams", "2", "--concurrency", "1:2"]
    argv += ["--duration", "1", "--warmup", "0.2", "--score-threshold", "2", "--quiet"]
    assert main([*argv, "--json", str(out_json), "--csv", str(out_csv)]) == 1
    assert "422:" in capsys.readouterr().out
    levels = json.loads(out_json.read_text())["levels"]
    assert [level["concurrency"] for level in levels] == [1, 2]
    for level in levels:
        assert level["frames"] == 0 and level["fps"] == 0
        assert set(level["errors"]) == {"422"} and level["errors"]["422"] > 0
        assert level["latency_ms"]["p50"] is None  # no answers, no percentiles
    rows = list(csv.DictReader(out_csv.open()))
    assert len(rows) == 2 and all(r["errors_by_status"].startswith("422:") for r in rows)
