"""benchmarks/latency_pi05.py at tiny size: every row runs, LeRobot's own PI05Policy row shares the weights, the
fast paths give the reference chunk, partial results are written as the run goes, and the bf16 check runs."""

from __future__ import annotations

import copy
import json
import sys

import pytest
import torch

from benchmarks import latency_pi05


def test_every_row_runs_on_one_module_and_the_fast_paths_give_the_same_chunk(monkeypatch, tmp_path):
    padding = latency_pi05.build_config(latency_pi05.parse_args([])).pi05_tokenizer_max_length // 2
    argv = ["--size", "tiny", "--repeats", "2", "--warmup", "1", "--batch-sizes", "1", "2"]
    args = latency_pi05.parse_args([*argv, "--prompt-tokens", str(padding)])
    written = []
    report = latency_pi05.run(args, lambda report: written.append(copy.deepcopy(report)))
    assert {(r["row"], r["batch_size"]) for r in report["results"]} == {
        (row, b) for row in latency_pi05.default_rows("cpu") for b in (1, 2)
    }
    assert (
        args.rows == latency_pi05.default_rows("cpu")
        and "cf2_int8" in args.rows
        and "cf2_vbf16" not in args.rows
    )
    # LeRobot's PI05Policy sampled the plugin's own module: flow NFE 10 is the same chunk, and the shortcuts of
    # pi05_fast_paths change no action (dropping the prompt's padding changes the float rounding at most), nor
    # does the sdpa kernel (the float rounding at most)
    for b in ("1", "2"):
        agreement = report["agreement"][b]
        floor = {
            f"{row}_1_vs_{torch.get_num_threads()}_threads_max_abs_diff"
            for row in ("cf2_unpacked", "lerobot10")
        }
        assert set(agreement) == set(latency_pi05.AGREEMENT_PAIRS) | (
            floor if torch.get_num_threads() > 1 else set()
        )
        assert all(0 <= difference <= 1e-5 for difference in agreement.values())
        # pi05_packed_vision on against off: the same chunk and prefix cache up to float32 rounding
        packed = report["packed_vision"][b]
        assert packed["cf2_max_abs"] <= 1e-5 and packed["cf2_action_std"] > 0
        assert packed["layers_holding_a_packed_copy"] == packed["layers"] > 0  # the path was taken
        assert all(0 <= error <= 1e-5 for error in packed["prefix_cache_relative_l2"].values())
        assert report["ratios"][b]["sampling_cf2_over_lerobot_pi05"] > 0
        assert set(report["memory_mb"][b]) == {
            f"{k}_{row}" for k in ("sampling", "chunk") for row in latency_pi05.default_rows("cpu")
        }
    assert "one copy of the weights" in report["settings"]["lerobot_row"]
    # half of the prompt positions are padding: the fast rows' prefix pass drops them, LeRobot's runs them all
    assert report["settings"]["prefix_tokens_fast_rows"] == report["settings"]["prefix_tokens"] - padding > 0
    # the int8 rows ran after every float row, on the converted prefix: close to the float cf chunk, not equal
    int8 = report["int8_prefix"]
    assert int8["converted_linear_layers"] > 0
    for b in ("1", "2"):
        assert 0 < int8["action_difference"][b]["cf2_relative_l2"] < 0.05
        assert all(0 < error < 0.05 for error in int8["prefix_cache_relative_l2"][b].values())
        assert report["ratios"][b]["chunk_cf2_int8_over_lerobot_pi05_int8"] > 0
    # a partial report after every repeat of every batch size, then the complete one
    partial = [r for r in written if not r["complete"]]
    assert len(partial) >= 4 and written[-1]["complete"]
    assert {r["sampling_ms"]["n"] for r in partial[0]["results"]} == {1}
    text = latency_pi05.table(report)
    assert "| lerobot PI05Policy | 10 | 1 |" in text and "| shortcut | 2 | 2 |" in text
    assert "| cf, sdpa | 2 | 1 |" in text and report["ratios"]["2"]["chunk_cf2_sdpa_over_cf2"] > 0
    assert "| cf, int8 prefix | 2 | 2 |" in text and "batch 2 int8 vs float cf chunk" in text
    assert "target sampling_cf2_over_lerobot_pi05 <= 0.2" in text and "PARTIAL" not in text
    # on a CPU no GPU peak is reported, and the machine is named by its CPU model where Linux gives one
    assert report["peak_cuda_mb"] is None and "peak GPU memory" not in text and "peak host RSS" in text
    model = latency_pi05.cpu_model()
    assert report["environment"]["device_name"] == (model or report["environment"]["device_name"])
    assert "PARTIAL" in latency_pi05.table(partial[0])
    latency_pi05.plot(report, tmp_path / "latency.png")
    assert (tmp_path / "latency.png").stat().st_size > 10_000


DIFF_KEYS = ("max_abs_diff", "mean_abs_diff", "relative_l2")


def test_dtype_diff_reports_bf16_against_fp32_on_the_same_weights(monkeypatch, tmp_path):
    out = tmp_path / "diff.json"
    monkeypatch.setattr(sys, "argv", ["latency_pi05.py", "--size", "tiny", "--dtype-diff", "--out", str(out)])
    latency_pi05.main()
    diffs = json.loads(out.read_text())["dtype_diff"]
    assert set(diffs) == {
        row
        for row, spec in latency_pi05.ROWS.items()
        if spec.method is not None and spec.fast and spec.phase == "float"
    }
    for diff in diffs.values():  # bf16 rounds, so the actions move, but far less than their own spread
        assert 0 < diff["max_abs_diff"] < diff["fp32_action_std"]
        assert 0 < diff["relative_l2"] < 0.1
    report = json.loads(out.read_text())
    cache = report["prefix_cache_relative_l2"]
    assert set(cache) == {"keys", "values"} and all(0 < error < 0.1 for error in cache.values())
    # the cf rows are also held against cf's float32 chunk on PyTorch's default kernels (the tower on MKL)
    assert report["reference_rows"] == {row: "cf2_unpacked" for row in ("cf2", "cf2_sdpa", "cf2_unpacked")}
    assert report["prefix_cache_reference_row"] == "cf2_unpacked"
    for row, diff in diffs.items():
        assert ("against_reference" in diff) == (row in report["reference_rows"])
        assert set(report["prefix_cache_relative_l2_by_row"][row]) == {"keys", "values"}
    assert diffs["cf2_unpacked"]["against_reference"] == {
        key: diffs["cf2_unpacked"][key] for key in DIFF_KEYS
    }
    # in float32 the packed tower only reorders sums: its chunk sits on the reference's, far below bf16's change
    packed = report["fp32_against_reference"]["cf2"]
    assert packed["max_abs_diff"] < 1e-4 < diffs["cf2"]["against_reference"]["max_abs_diff"]


def test_dtype_diff_weighs_the_vision_cast_against_its_float_twin(monkeypatch, tmp_path):
    out = tmp_path / "diff.json"
    argv = ["--size", "tiny", "--dtype-diff", "--rows", "cf2_vbf16", "--out", str(out)]  # cf2 joins it
    monkeypatch.setattr(sys, "argv", ["latency_pi05.py", *argv])
    latency_pi05.main()
    report = json.loads(out.read_text())
    # its float twin runs first (the cast cannot be undone); without an MKL row there is no reference chunk
    assert list(report["dtype_diff"]) == ["cf2", "cf2_vbf16"] and report["reference_rows"] == {}
    assert report["prefix_cache_reference_row"] == "cf2"
    cast, plain = report["dtype_diff"]["cf2_vbf16"], report["dtype_diff"]["cf2"]
    assert "against_reference" not in cast and cast != plain  # the cast moved the chunk again
    assert all(0 < diff["relative_l2"] < 0.1 for diff in (cast, plain))
    # the bf16 tower moves the cache further from float32 than bf16 Gemma alone does
    by_row = report["prefix_cache_relative_l2_by_row"]
    assert by_row["cf2_vbf16"]["keys"] > by_row["cf2"]["keys"] > 0


def test_vision_bf16_rows_run_after_the_float_rows_on_the_converted_tower():
    rows = ["cf2", "lerobot10", "cf2_vbf16", "shortcut2_vbf16", "lerobot10_vbf16"]
    args = latency_pi05.parse_args(["--size", "tiny", "--repeats", "1", "--warmup", "1", "--rows", *rows])
    report = latency_pi05.run(args)
    assert [r["row"] for r in report["results"]] == rows
    assert [r["prefix"] for r in report["results"]] == ["float"] * 2 + ["vision_bf16"] * 3
    converted = report["vision_bf16"]
    assert converted["converted_parameters"] > 0 and "int8_prefix" not in report
    difference = converted["action_difference"]["1"]
    assert (
        0 < difference["cf2_relative_l2"] < 0.05
    )  # rounded image features: close to the float chunk, not equal
    assert 0 < difference["cf2_vbf16_vs_cf2_max_abs"] < difference["cf2_action_std"]
    assert all(0 < error < 0.05 for error in converted["prefix_cache_relative_l2"]["1"].values())
    ratios = report["ratios"]["1"]
    assert (
        ratios["chunk_cf2_vbf16_over_lerobot_pi05_vbf16"] > 0
        and ratios["chunk_cf2_vbf16_over_lerobot_pi05"] > 0
    )
    text = latency_pi05.table(report)
    assert "| cf, vision bf16 | 2 | 1 |" in text and "batch 1 vision_bf16 vs float cf chunk" in text
    assert "not a target: cf with a bf16 vision tower" in text


def test_rows_of_two_conversions_or_int8_off_the_cpu_are_refused(capsys):
    with pytest.raises(SystemExit):
        latency_pi05.parse_args(["--rows", "cf2", "cf2_int8", "cf2_vbf16"])
    assert "mixes rows of two prefix conversions (int8, vision_bf16)" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        latency_pi05.parse_args(["--device", "cuda", "--rows", "cf2_int8"])
    assert "int8 rows run on a CPU only" in capsys.readouterr().err
    on_gpu = latency_pi05.parse_args(
        ["--device", "cuda"]
    ).rows  # the README's one GPU command converts the tower
    assert "cf2_vbf16" in on_gpu and not any(latency_pi05.ROWS[row].int8 for row in on_gpu)


def test_sampling_only_runs_skip_the_chunk_and_compare_sampler_outputs():
    args = latency_pi05.parse_args(
        [
            "--size",
            "tiny",
            "--repeats",
            "1",
            "--warmup",
            "0",
            "--kinds",
            "sampling",
            "--rows",
            "flow10",
            "lerobot10",
        ]
    )
    report = latency_pi05.run(args)
    assert all("chunk_ms" not in r and r["sampling_ms"]["n"] == 1 for r in report["results"])
    agreement = report["agreement"]["1"]
    assert agreement["flow10_vs_lerobot_max_abs_diff"] == 0.0
    floor = f"lerobot10_1_vs_{torch.get_num_threads()}_threads_max_abs_diff"  # with more than one thread
    assert set(agreement) - {"flow10_vs_lerobot_max_abs_diff"} <= {floor}
    assert set(report["ratios"]["1"]) >= {"sampling_flow10_over_lerobot_pi05"}
    assert "chunk_flow10_over_lerobot_pi05" not in report["ratios"]["1"]
    assert "| flow | 10 | 1 |" in latency_pi05.table(report) and "| - |" in latency_pi05.table(report)


def test_the_bf16_cast_of_the_dtype_check_leaves_pi05s_fp32_parameters_untouched():
    args = latency_pi05.parse_args(["--size", "tiny"])
    policy = latency_pi05.build_policy(args)
    module = policy.model.backbone.pi05.paligemma_with_expert
    before = {name: p.detach().clone() for name, p in module.named_parameters()}
    latency_pi05.to_pi05_bfloat16(module)
    after = dict(module.named_parameters())
    kept = [name for name, p in after.items() if p.dtype == before[name].dtype]
    assert any("vision_tower" in name for name in kept) and any("layernorm.dense" in name for name in kept)
    assert all(torch.equal(after[name], before[name]) for name in kept)  # not rounded through bf16
    cast = [name for name, p in after.items() if p.dtype == torch.bfloat16]
    assert any("mlp" in name for name in cast) and len(cast) + len(kept) == len(after)


def test_dtype_diff_refuses_what_it_cannot_compare(capsys):
    with pytest.raises(SystemExit):
        latency_pi05.parse_args(["--dtype-diff", "--kinds", "sampling"])
    assert "keep 'chunk'" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="int8 and PI05Policy rows are not compared"):
        latency_pi05.dtype_diff(
            latency_pi05.parse_args(["--size", "tiny", "--dtype-diff", "--rows", "cf2_int8"])
        )
