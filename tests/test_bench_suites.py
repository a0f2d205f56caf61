"""``drivemamba bench``: the decoder suite's memory measurement, and ``bench all`` running the suites
(at tiny sizes) through their real code paths into an output folder of tables and plots."""

from __future__ import annotations

import argparse

from drivemamba.bench import commands
from drivemamba.bench.decoder import Point, fresh_processes, measure


def test_decoder_peak_memory_grows_with_the_sensor_tokens():
    # through the suite's own path: each size in a fresh process (the allocator settings stay there)
    small, large = (Point("image", 0, 0, 2, tokens, 16) for tokens in (500, 8000))
    with fresh_processes() as pool:
        for kind in ("mamba", "attention"):
            a = measure(pool, small, kind, "test", repeats=1, warmup=0, threads=1)
            b = measure(pool, large, kind, "test", repeats=1, warmup=0, threads=1)
            assert a.peak_bytes > 0 and a.seconds > 0 and a.parameters > 0
            # ~16x the tokens: the forward's working set is several times larger
            assert b.peak_bytes > 3 * a.peak_bytes, kind


def test_bench_all_runs_every_suite_and_writes_tables_plots_and_times(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    commands.register(parser.add_subparsers())
    assert {"scan", "modules", "runtimes", "decoder", "all"} <= set(commands._SUITES)
    # 'bench all' takes each suite's parser defaults; shrink them to seconds. runtimes exports ONNX
    # (minutes), so it is left out here.
    commands._SUITES.pop("runtimes")
    commands._SUITES.pop("server", None)
    commands._SUITES["scan"].set_defaults(lengths=[64], d=8, n=4, repeats=1, reference_prefix=32)
    commands._SUITES["modules"].set_defaults(variants=["test"], frames=1, warmup=0)
    commands._SUITES["decoder"].set_defaults(
        variant="test", resolutions=["128x352"], memory_frames=[4], repeats=1, warmup=0
    )
    args = parser.parse_args(["bench", "--threads", "1", "all", "--out", str(tmp_path)])
    assert args.func(args) == 0

    printed = capsys.readouterr().out
    for suite in ("scan", "modules", "decoder"):
        assert f"== bench {suite} ==" in printed
        table = (tmp_path / f"{suite}.md").read_text()
        assert table.count("|") > 10
        assert (tmp_path / f"{suite}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    decoder = (tmp_path / "decoder.md").read_text()
    assert "attn / mamba" in decoder and "1056" in decoder  # 128x352: 6 x 8 x 22 sensor tokens
    assert "largest image size" in decoder
    summary = (tmp_path / "summary.md").read_text()
    for suite in ("scan", "modules", "decoder", "total"):
        assert f"| {suite} " in summary
