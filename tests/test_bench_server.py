"""``drivemamba bench server``: two real servers (batching off and on) and the runtime in process,
measured through the loadtest's code path into a table and a plot (slow: two servers start)."""

from __future__ import annotations

import pytest

from drivemamba.bench import server


@pytest.mark.slow
def test_bench_server_measures_both_servers_and_the_runtime(tmp_path, capsys):
    assert server.run("test", 0, [1, 2], duration_s=3, warmup_s=0.5, threads=1, out=tmp_path) == 0
    table = (tmp_path / "server.md").read_text()
    assert "bench server: test (random weights)" in capsys.readouterr().out
    lines = [line.strip("|").split("|") for line in table.splitlines() if line.startswith("|")]
    rows = {cells[0].strip(): [c.strip() for c in cells[1:]] for cells in lines}
    assert float(rows["in process (1)"][0]) > 0
    for streams in ("1", "2"):
        off_fps, _, on_fps, _, on_batch = (float(x) for x in rows[streams][:5])
        assert off_fps > 0 and on_fps > 0 and 1 <= on_batch <= int(streams)
    assert "errors: {'batching off': 0, 'batching on': 0}" in table
    assert (tmp_path / "server.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
