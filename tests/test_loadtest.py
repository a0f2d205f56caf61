"""``drivemamba loadtest`` against a real server process on 127.0.0.1 (the test variant): the native and
perf_analyzer CSVs, stability windows, the request-rate mode and perf_analyzer's input data."""

from __future__ import annotations

import asyncio
import base64
import csv
import json

import httpx
import numpy as np
import pytest

from drivemamba.cli import main
from drivemamba.clients.loadtest import (
    PERF_ANALYZER_COLUMNS,
    Window,
    parse_range,
    parse_rate_range,
    run_loadtest,
    settle,
    write_csv,
)

PERF_ANALYZER_HEADER = (
    "Concurrency,Inferences/Second,Client Send,Network+Server Send/Recv,Server Queue,Server Compute Input,"
    "Server Compute Infer,Server Compute Output,Client Recv,p50 latency,p90 latency,p95 latency,p99 latency"
)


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
    assert parse_rate_range("2") == [2.0]
    assert parse_rate_range("2:8:2") == [2.0, 4.0, 6.0, 8.0]
    assert parse_rate_range("0.5:1.5:0.5") == [0.5, 1.0, 1.5]
    for bad in ("0:2", "4:1", "1:2:0", "1:2:3:4", "a", "nan"):
        with pytest.raises(ValueError):
            parse_rate_range(bad)


def windows(figures):
    """Fake window results: (frames/s, mean latency ms) -> Windows of 1 s, and a check that the rule
    never asks for a window past the one it stopped at."""
    for i, (fps, latency) in enumerate(figures):
        yield Window(float(i), float(i + 1), fps, latency)
    raise AssertionError("the stability rule asked for a window past the end")


def test_the_stability_rule_stops_at_the_first_window_whose_last_three_agree():
    figures = [(10.0, 100.0), (5.0, 200.0), (10.0, 100.0), (10.5, 101.0), (10.2, 99.0), (99.0, 1.0)]
    taken, stable = settle(windows(figures), percentage=10, max_trials=10)
    assert len(taken) == 5 and stable is True  # windows 3..5 agree; window 4's last three (5, 10, 10.5) did not
    # the same windows with a tighter bound never agree: every window up to max_trials, flagged unstable
    taken, stable = settle(windows(figures[:5]), percentage=1, max_trials=5)
    assert len(taken) == 5 and stable is False
    # throughput alone agreeing is not enough, nor is latency alone
    taken, stable = settle(windows([(10.0, 100.0), (10.0, 150.0), (10.0, 100.0), (10.0, 150.0)]), 10, 4)
    assert len(taken) == 4 and stable is False
    taken, stable = settle(windows([(10.0, 100.0), (14.0, 100.0), (10.0, 100.0)]), 10, 3)
    assert len(taken) == 3 and stable is False
    # windows without answers (0 frames/s, no latency) are never stable, even when they all agree
    taken, stable = settle(windows([(0.0, float("nan"))] * 3), 10, 3)
    assert len(taken) == 3 and stable is False
    # fewer trials than the stability window: measured, but not judged
    taken, stable = settle(windows([(10.0, 100.0), (5.0, 50.0)]), 10, 2)
    assert len(taken) == 2 and stable is None


def test_loadtest_serves_frames_and_writes_json_and_csv(server, tmp_path, capsys):
    out_json, out_csv = tmp_path / "load.json", tmp_path / "load.csv"
    argv = ["loadtest", "--server", server, "--token", "t0k", "--streams", "2", "--concurrency", "1:2:1"]
    argv += ["--duration", "1", "--warmup", "0.5", "--max-trials", "3"]
    assert main([*argv, "--json", str(out_json), "--csv", str(out_csv), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "frames/s" in printed and "p99" in printed and "stable" in printed
    body = json.loads(out_json.read_text())
    assert body["model"]["name"] == "test-random-0"
    assert body["settings"]["csv_format"] == "native" and body["settings"]["max_trials"] == 3
    assert [level["concurrency"] for level in body["levels"]] == [1, 2]
    for level in body["levels"]:
        assert level["frames"] > 0 and level["errors"] == {}
        assert level["fps"] == pytest.approx(level["frames"] / level["duration_s"])
        assert level["windows"] == 3 and isinstance(level["stable"], bool) and len(level["window_fps"]) == 3
        assert level["duration_s"] >= 3.0  # the three windows merged
        lat = level["latency_ms"]
        assert 0 < lat["p50"] <= lat["p90"] <= lat["p95"] <= lat["p99"] <= lat["max"]
        assert lat["mean"] <= lat["max"] and lat["std"] >= 0
        server_ms = level["server_ms"]
        assert 0 < server_ms["inference"] <= server_ms["total"] < lat["max"]
        assert level["client_overhead_ms"] > 0  # the HTTP exchange costs something beyond the server's own total
        assert 1 <= level["batch_size"] <= 2
        assert level["request_rate"] is None and level["delayed"] == 0 and level["sent"] >= level["frames"] - 2
    rows = list(csv.DictReader(out_csv.open()))
    assert [int(r["concurrency"]) for r in rows] == [1, 2]
    assert all(int(r["frames"]) > 0 and r["errors"] == "0" and r["windows"] == "3" for r in rows)
    assert float(rows[0]["latency_p50_ms"]) == pytest.approx(body["levels"][0]["latency_ms"]["p50"], abs=1e-3)


def test_the_perf_analyzer_csv_has_its_columns_in_microseconds_sorted_by_throughput(server, tmp_path):
    _, results = asyncio.run(run_loadtest(server, 2, [1, 2], 1.0, 0.5, token="t0k", progress=False, max_trials=3))
    native, ours = tmp_path / "native.csv", tmp_path / "pa.csv"
    write_csv(native, results)
    write_csv(ours, results, "perf_analyzer")
    lines = ours.read_text().splitlines()
    assert lines[0] == PERF_ANALYZER_HEADER and len(lines) == 3
    rows = list(csv.DictReader(ours.open()))
    throughput = [float(r["Inferences/Second"]) for r in rows]
    assert throughput == sorted(throughput)
    by_level = {int(r["concurrency"]): r for r in csv.DictReader(native.open())}
    for row in rows:
        values = {column: row[column] for column in PERF_ANALYZER_COLUMNS[1:]}
        assert all(v.isdigit() for v in values.values()), values  # integer microseconds
        assert row["Client Send"] == row["Client Recv"] == "0"  # not measured apart (the docstring says so)
        same = by_level[int(row["Concurrency"])]
        assert float(row["Inferences/Second"]) == float(same["fps"])  # the same run's frames/s
        for q in (50, 90, 95, 99):
            assert abs(int(row[f"p{q} latency"]) - 1000 * float(same[f"latency_p{q}_ms"])) <= 1
        assert int(row["p50 latency"]) <= int(row["p90 latency"]) <= int(row["p95 latency"]) <= int(row["p99 latency"])
        assert abs(int(row["Server Compute Infer"]) - 1000 * float(same["server_inference_ms"])) <= 1
        assert abs(int(row["Server Queue"]) - 1000 * float(same["server_queue_ms"])) <= 1
        # as perf_analyzer's, the columns add up to the mean latency (up to the truncation of each)
        total = sum(int(v) for k, v in values.items() if not k.endswith("latency"))
        assert abs(total - 1000 * float(same["latency_mean_ms"])) <= 8
        # the part we cannot split: the native client share plus the server's own handling outside its stages
        assert int(row["Network+Server Send/Recv"]) >= 1000 * float(same["client_overhead_ms"]) - 1


def test_the_request_rate_mode_sends_on_schedule(server, tmp_path, capsys):
    out_json, out_csv = tmp_path / "rate.json", tmp_path / "rate.csv"
    argv = ["loadtest", "--server", server, "--token", "t0k", "--request-rate-range", "2", "--duration", "2"]
    argv += ["--warmup", "0.25", "--max-trials", "3", "--csv-format", "perf_analyzer", "--quiet"]
    assert main([*argv, "--json", str(out_json), "--csv", str(out_csv)]) == 0
    assert "sent/s" in capsys.readouterr().out
    (level,) = json.loads(out_json.read_text())["levels"]
    assert level["request_rate"] == 2.0 and level["concurrency"] is None and level["streams"] == 4
    assert level["achieved_rate"] == pytest.approx(2.0, rel=0.25)
    assert level["fps"] == pytest.approx(2.0, rel=0.25) and level["errors"] == {}
    assert level["delayed"] == 0  # the test server answers well within the 4 streams' 2 s
    lines = out_csv.read_text().splitlines()
    assert lines[0] == PERF_ANALYZER_HEADER.replace("Concurrency", "Request Rate", 1)
    assert lines[1].startswith("2,")


def test_a_request_rate_with_a_concurrency_is_refused(capsys):
    with pytest.raises(SystemExit) as stopped:
        main(["loadtest", "--concurrency", "1:2", "--request-rate-range", "2:4:2"])
    assert stopped.value.code == 2
    assert "--request-rate-range: not allowed with argument --concurrency" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="--request-rate-range: a rate range is"):
        main(["loadtest", "--request-rate-range", "0:2"])
    with pytest.raises(SystemExit, match="--max-trials"):
        main(["loadtest", "--max-trials", "0"])


def test_a_wrong_token_stops_the_run_with_a_message_not_a_traceback(server, capsys):
    argv = ["loadtest", "--server", server, "--token", "wrong", "--concurrency", "1", "--duration", "1", "--quiet"]
    assert main(argv) == 2
    assert "401" in capsys.readouterr().err


def test_refused_frames_are_counted_as_errors_and_the_level_warned_unstable(server, tmp_path, capsys):
    # a score threshold above 1 is refused by the server (422) for every frame, before it runs
    out_json, out_csv = tmp_path / "load.json", tmp_path / "load.csv"
    argv = ["loadtest", "--server", server, "--token", "t0k", "--streams", "2", "--concurrency", "1:2"]
    argv += ["--duration", "0.5", "--warmup", "0.2", "--max-trials", "3", "--score-threshold", "2", "--quiet"]
    assert main([*argv, "--json", str(out_json), "--csv", str(out_csv)]) == 1
    captured = capsys.readouterr()
    assert "422:" in captured.out
    warnings = [line for line in captured.err.splitlines() if "is not stable" in line]
    assert len(warnings) == 2 and "concurrency 1 is not stable: after 3 windows" in warnings[0]
    levels = json.loads(out_json.read_text())["levels"]
    assert [level["concurrency"] for level in levels] == [1, 2]
    for level in levels:
        assert level["frames"] == 0 and level["fps"] == 0 and level["stable"] is False and level["windows"] == 3
        assert set(level["errors"]) == {"422"} and level["errors"]["422"] > 0
        assert level["latency_ms"]["p50"] is None  # no answers, no percentiles
    rows = list(csv.DictReader(out_csv.open()))
    assert len(rows) == 2 and all(r["errors_by_status"].startswith("422:") and r["stable"] == "false" for r in rows)


def test_the_perf_analyzer_input_data_plays_as_sequences_on_the_v2_endpoint(server, tmp_path, capsys):
    """What perf_analyzer does with the file (it cannot be installed here): each data stream to one
    sequence ID, sequence_start on its first step and sequence_end on its last, the tensors binary,
    as the model's metadata declares them; then the same streams again, as new sequences."""
    data_path = tmp_path / "pa_data.json"
    argv = ["loadtest", "--server", server, "--token", "t0k", "--perf-analyzer-data", str(data_path)]
    assert main([*argv, "--streams", "2", "--perf-analyzer-steps", "3"]) == 0
    assert "perf_analyzer -m drivemamba" in capsys.readouterr().out
    streams = json.loads(data_path.read_text())["data"]
    assert len(streams) == 2 and all(len(stream) == 3 for stream in streams)
    auth = {"authorization": "Bearer t0k"}
    with httpx.Client(base_url=server, headers=auth, timeout=60) as http:
        metadata = http.get("/v2/models/drivemamba").json()
        inputs = {i["name"]: i for i in metadata["inputs"]}
        assert set(streams[0][0]) == set(inputs)  # every input, no other
        dtypes = {"UINT8": np.uint8, "FP32": np.float32, "FP64": np.float64, "INT64": np.int64}
        for _ in range(2):
            for sequence_id, stream in enumerate(streams, start=1):
                for k, step in enumerate(stream):
                    entries, blobs = [], []
                    for name, value in step.items():
                        spec = inputs[name]
                        if isinstance(value, dict):
                            blob = base64.b64decode(value["b64"])
                        else:
                            blob = np.asarray(value, dtype=dtypes[spec["datatype"]]).tobytes()
                        assert len(blob) == np.prod(spec["shape"]) * np.dtype(dtypes[spec["datatype"]]).itemsize
                        entries.append({**spec, "parameters": {"binary_data_size": len(blob)}})
                        blobs.append(blob)
                    parameters = {"sequence_id": sequence_id, "sequence_start": k == 0, "sequence_end": k == 2}
                    header = json.dumps({"inputs": entries, "parameters": parameters}).encode()
                    answer = http.post(
                        "/v2/models/drivemamba/infer",
                        content=header + b"".join(blobs),
                        headers={"Inference-Header-Content-Length": str(len(header))},
                    )
                    assert answer.status_code == 200, answer.text
                    assert answer.json()["parameters"]["frame_index"] == k
