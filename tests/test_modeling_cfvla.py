import logging

import pytest
import torch
from helpers import CHUNK, raw_batch, tiny_config, tiny_stats

from lerobot_policy_cfvla import CFVLAPolicy
from lerobot_policy_cfvla.methods import make_method


def _count_calls(policy):
    """Wrap the backbone's encode/predict to count calls and record the times asked for."""
    counts = {"encode": 0, "predict": [], "step": []}
    backbone = policy.model.backbone
    encode, predict = backbone.encode, backbone.predict

    def counting_encode(batch):
        counts["encode"] += 1
        return encode(batch)

    def counting_predict(context, x, t, *d):
        counts["predict"].append(round(float(t[0]), 4))
        counts["step"].append(round(float(d[0][0]), 4) if d else None)
        return predict(context, x, t, *d)

    backbone.encode, backbone.predict = counting_encode, counting_predict
    return counts


@pytest.mark.parametrize(
    ("overrides", "expected_times"),
    [
        ({"method": "cf"}, [1.0, 0.1]),
        ({"method": "cf", "refinement": False}, [1.0]),
        ({"method": "cf", "force_phase": 1, "fine_time": 0.25}, [1.0, 0.25]),
        ({"method": "flow", "num_inference_steps": 10}, [round(1 - i / 10, 4) for i in range(10)]),
        ({"method": "flow", "num_inference_steps": 2}, [1.0, 0.5]),
        ({"method": "mip"}, [1.0, 0.1]),
        ({"method": "shortcut"}, [1.0, 0.5]),
        ({"method": "shortcut", "num_inference_steps": 1}, [1.0]),
        ({"method": "shortcut", "num_inference_steps": 4}, [1.0, 0.75, 0.5, 0.25]),
    ],
)
def test_expert_evaluations_per_chunk_and_one_encoding(make_policy, overrides, expected_times):
    policy, pre, _ = make_policy(**overrides)
    policy.eval()
    counts = _count_calls(policy)
    chunk = policy.predict_action_chunk(pre(raw_batch(3, with_actions=False)))
    assert chunk.shape == (3, CHUNK, 2)
    assert counts["encode"] == 1
    assert counts["predict"] == expected_times
    assert policy.method.num_evaluations(policy.trained_steps) == len(expected_times)
    steps = (
        [round(1 / len(expected_times), 4)] * len(expected_times)
        if overrides["method"] == "shortcut"
        else None
    )
    assert counts["step"] == (steps or [None] * len(expected_times))


def test_training_encodes_once_and_runs_phase_specific_passes(make_policy):
    policy, pre, _ = make_policy(phase1_steps=1)
    counts = _count_calls(policy)
    batch = pre(raw_batch(4))
    _, logs = policy.forward(batch)
    assert logs["phase"] == 1.0 and {"loss_endpoint", "loss_proxy"} <= set(logs)
    assert counts["encode"] == 1 and counts["predict"] == [1.0, 0.1]
    policy.update()
    _loss, logs = policy.forward(batch)
    assert logs["phase"] == 2.0 and {"loss_fine", "loss_kl"} <= set(logs)
    assert counts["encode"] == 2 and counts["predict"][2:] == [1.0, 0.1]


def test_phase_switches_after_k_optimizer_steps_and_force_phase(make_policy):
    policy, pre, _ = make_policy(phase1_steps=3)
    batch = pre(raw_batch(2))
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    phases = []
    for _ in range(5):
        loss, logs = policy.forward(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        policy.update()
        phases.append(logs["phase"])
    assert phases == [1.0, 1.0, 1.0, 2.0, 2.0]
    assert policy.trained_steps == 5
    # The method reads its settings from the config it was built with (as a reload with overrides does).
    policy.config.force_phase = 1
    policy.method = make_method(policy.config)
    assert policy.forward(batch)[1]["phase"] == 1.0
    policy.config.force_phase = None
    policy.config.phase1_steps = 0  # "w/o Phase I": joint objective from step 0
    policy.method = make_method(policy.config)
    assert policy.phase == 2


def test_gradients_reach_every_parameter_in_phase_two(make_policy):
    policy, pre, _ = make_policy(phase1_steps=0)
    loss, _ = policy.forward(pre(raw_batch(4)))
    loss.backward()
    missing = [n for n, p in policy.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert missing == []


def test_variance_head_only_with_variance_modelling(make_policy):
    assert make_policy()[0].model.backbone.log_var_head is not None
    assert make_policy(variance_modeling=False)[0].model.backbone.log_var_head is None
    assert make_policy(method="flow")[0].model.backbone.log_var_head is None
    policy, pre, _ = make_policy(variance_modeling=False, phase1_steps=0)
    loss, logs = policy.forward(pre(raw_batch(2)))
    assert torch.isfinite(loss) and abs(logs["coarse_std"] - (1 / 81) ** 0.5) < 1e-6


def test_save_load_gives_identical_actions_and_keeps_phase_counter(make_policy, tmp_path):
    policy, pre, _ = make_policy(phase1_steps=2)
    for _ in range(3):
        policy.update()
    policy.save_pretrained(tmp_path)
    loaded = CFVLAPolicy.from_pretrained(tmp_path)
    assert loaded.trained_steps == 3 and loaded.phase == 2
    policy.eval()
    batch = pre(raw_batch(2, with_actions=False))
    torch.manual_seed(7)
    expected = policy.predict_action_chunk(batch)
    torch.manual_seed(7)
    actual = loaded.predict_action_chunk(batch)
    torch.testing.assert_close(actual, expected, rtol=0, atol=0)
    for name, tensor in policy.state_dict().items():
        assert torch.equal(tensor, loaded.state_dict()[name]), name


def test_loading_refuses_missing_or_mismatched_weights(make_policy, tmp_path):
    policy, _, _ = make_policy()
    policy.save_pretrained(tmp_path)
    (tmp_path / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="No weights file"):
        CFVLAPolicy.from_pretrained(tmp_path)
    policy.save_pretrained(tmp_path)
    bigger = tiny_config(lite_dim=64)
    with pytest.raises(ValueError, match=r"variance_modeling=False \(saved: True\)"):
        CFVLAPolicy.from_pretrained(tmp_path, config=tiny_config(variance_modeling=False))
    with pytest.raises(ValueError, match=r"other network sizes.*lite_dim=64 \(saved: 32\)"):
        CFVLAPolicy.from_pretrained(tmp_path, config=bigger)
    # a key mismatch the saved config does not explain (a hand-edited file) is still refused
    saved = policy.state_dict()
    saved.pop("model.backbone.log_var_head.bias")
    from safetensors.torch import save_file

    save_file({k: v.contiguous() for k, v in saved.items()}, tmp_path / "model.safetensors")
    with pytest.raises(RuntimeError, match="does not match"):
        CFVLAPolicy.from_pretrained(tmp_path)


@pytest.mark.parametrize(
    "override",
    ["--fine_time=0.3", "--coarse_input=zeros", "--phase1_steps=0", "--force_phase=1"],
)
def test_a_checkpoint_loaded_with_changed_training_settings_refuses_to_sample_until_trained(
    make_policy, tmp_path, override
):
    from lerobot.configs.policies import PreTrainedConfig

    policy, pre, _ = make_policy()
    policy.save_pretrained(tmp_path)
    config = PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=[override])
    loaded = CFVLAPolicy.from_pretrained(tmp_path, config=config)
    batch = pre(raw_batch(2, with_actions=False))
    field, value = override.removeprefix("--").split("=")
    with pytest.raises(RuntimeError, match=rf"{field}=.*{value}.*\(saved: .*\).*Drop these"):
        loaded.predict_action_chunk(batch)
    loaded.update()  # fine-tuning with the new value is allowed: after an optimizer step it samples
    assert loaded.predict_action_chunk(batch).shape == (2, CHUNK, 2)


def test_a_setting_only_another_method_reads_does_not_block_sampling(make_policy, tmp_path):
    from lerobot.configs.policies import PreTrainedConfig

    policy, pre, _ = make_policy(method="flow")
    policy.update()
    policy.save_pretrained(tmp_path)
    overrides = ["--phase1_steps=10", "--fine_time=0.3", "--shortcut_grid=4", "--mip_fine_time=0.5"]
    loaded = CFVLAPolicy.from_pretrained(
        tmp_path, config=PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=overrides)
    )
    batch = pre(raw_batch(2, with_actions=False))
    assert loaded.predict_action_chunk(batch).shape == (2, CHUNK, 2)  # a flow network reads none of them


@pytest.mark.parametrize(
    "overrides",
    [
        ["--shortcut_map_nfe=null", "--num_inference_steps=4"],  # steps the checkpoint never learnt
        ["--shortcut_grid=16", "--num_inference_steps=16"],
        ["--shortcut_map_fraction=0.25"],
    ],
)
def test_a_shortcut_checkpoint_loaded_with_other_learnt_steps_refuses_to_sample_until_trained(
    make_policy, tmp_path, overrides
):
    from lerobot.configs.policies import PreTrainedConfig

    policy, pre, _ = make_policy(method="shortcut", shortcut_map_nfe=2)
    policy.update()  # a trained shortcut policy (its own method from the start: it samples)
    policy.save_pretrained(tmp_path)
    batch = pre(raw_batch(2, with_actions=False))
    assert CFVLAPolicy.from_pretrained(tmp_path).predict_action_chunk(batch).shape == (2, CHUNK, 2)
    with pytest.raises(Exception) as parsing:  # a sampling override alone fails when the config is parsed
        PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=["--num_inference_steps=4"])
    cause = parsing.value.__cause__ or parsing.value.__context__ or parsing.value
    assert "learns flow-map steps for NFE 2 only" in str(cause)
    config = PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=overrides)
    loaded = CFVLAPolicy.from_pretrained(tmp_path, config=config)
    field = overrides[0].removeprefix("--").split("=")[0]
    with pytest.raises(RuntimeError, match=rf"{field}=.*\(saved: .*\).*Drop these"):
        loaded.predict_action_chunk(batch)


def test_a_recipe_change_at_load_is_refused_with_the_fields_to_set(make_policy, tmp_path):
    from lerobot.configs.policies import PreTrainedConfig

    policy, _, _ = make_policy()
    policy.save_pretrained(tmp_path)
    config = PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=["--recipe=release"])
    with pytest.raises(
        ValueError, match=r"recipe='release' \(saved: 'paper'\).*--policy.coarse_inference=mean"
    ):
        CFVLAPolicy.from_pretrained(tmp_path, config=config)


def test_inference_settings_may_change_at_load(make_policy, tmp_path):
    from lerobot.configs.policies import PreTrainedConfig

    policy, pre, _ = make_policy()
    policy.save_pretrained(tmp_path)
    overrides = [
        "--coarse_inference=mean",
        "--fine_step_size=0.1",
        "--refinement=false",
        "--n_action_steps=2",
    ]
    config = PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=overrides)
    loaded = CFVLAPolicy.from_pretrained(tmp_path, config=config)
    assert loaded.predict_action_chunk(pre(raw_batch(2, with_actions=False))).shape == (2, CHUNK, 2)


@pytest.mark.parametrize("method", ["flow", "shortcut"])
def test_sampling_noise_scale_scales_the_drawn_noise_and_may_change_at_load(make_policy, tmp_path, method):
    from lerobot.configs.policies import PreTrainedConfig

    policy, pre, _ = make_policy(method=method)
    policy.eval()
    policy.save_pretrained(tmp_path)
    config = PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=["--sampling_noise_scale=0.5"])
    cooled = CFVLAPolicy.from_pretrained(tmp_path, config=config)
    batch = pre(raw_batch(2, with_actions=False))
    torch.manual_seed(3)
    noise = torch.randn(2, CHUNK, policy.model.backbone.chunk_dim)
    torch.manual_seed(3)
    drawn = cooled.predict_action_chunk(batch)
    torch.testing.assert_close(
        drawn, policy.predict_action_chunk(batch, noise=0.5 * noise), rtol=0, atol=1e-6
    )
    assert not torch.allclose(drawn, policy.predict_action_chunk(batch, noise=noise), atol=1e-3)
    # noise passed in is used as given
    given = cooled.predict_action_chunk(batch, noise=noise)
    torch.testing.assert_close(given, policy.predict_action_chunk(batch, noise=noise), rtol=0, atol=1e-6)


def test_a_noise_scale_set_on_a_cf_policys_config_after_validation_is_refused_at_sampling(make_policy):
    policy, pre, _ = make_policy(method="cf")
    policy.config.sampling_noise_scale = 0.5  # bypasses the config's own check
    with pytest.raises(ValueError, match="applies to method=flow and shortcut only, not cf"):
        policy.predict_action_chunk(pre(raw_batch(1, with_actions=False)))


def test_another_policy_types_checkpoint_is_named(tmp_path):
    import json

    (tmp_path / "config.json").write_text(json.dumps({"type": "act"}))
    with pytest.raises(ValueError, match="policy type 'act', not a CF-VLA"):
        CFVLAPolicy.from_pretrained(tmp_path, config=tiny_config())


def test_select_action_serves_queue_and_reset_clears_it(make_policy):
    policy, pre, _ = make_policy(n_action_steps=3)
    policy.eval()
    counts = _count_calls(policy)
    batch = pre(raw_batch(2, with_actions=False))
    torch.manual_seed(0)
    first = [policy.select_action(batch) for _ in range(3)]
    assert counts["encode"] == 1
    policy.select_action(batch)
    assert counts["encode"] == 2
    policy.reset()
    torch.manual_seed(0)
    again = policy.select_action(batch)
    torch.testing.assert_close(again, first[0], rtol=0, atol=0)
    assert first[0].shape == (2, 2)


def test_batched_chunks_match_single_observations(make_policy):
    policy, pre, _ = make_policy(coarse_inference="mean")
    policy.eval()
    raw = raw_batch(3, with_actions=False)
    noise = torch.randn(3, CHUNK, 2)
    batched = policy.predict_action_chunk(pre(dict(raw)), noise=noise)
    for i in range(3):
        single = {
            "observation.image": raw["observation.image"][i : i + 1],
            "observation.state": raw["observation.state"][i : i + 1],
            "task": [raw["task"][i]],
        }
        out = policy.predict_action_chunk(pre(single), noise=noise[i : i + 1])
        torch.testing.assert_close(out, batched[i : i + 1], rtol=1e-4, atol=1e-5)


def test_policy_rejects_unprocessed_batches_and_bad_shapes(make_policy):
    policy, pre, _ = make_policy()
    with pytest.raises(KeyError, match="preprocessor"):
        policy.predict_action_chunk(raw_batch(2, with_actions=False))
    batch = pre(raw_batch(2))
    batch["action"] = batch["action"][:, :3]
    with pytest.raises(ValueError, match="chunk_size"):
        policy.forward(batch)


def test_padded_steps_do_not_change_the_loss(make_policy):
    policy, pre, _ = make_policy(phase1_steps=0)
    batch = pre(raw_batch(2))
    batch["action_is_pad"][:, 5:] = True
    torch.manual_seed(0)
    base, _ = policy.forward(batch)
    batch["action"][:, 5:] += 100.0
    torch.manual_seed(0)
    changed, _ = policy.forward(batch)
    torch.testing.assert_close(base, changed)


def test_reduction_none_gives_per_sample_losses(make_policy):
    policy, pre, _ = make_policy()
    losses, _ = policy.forward(pre(raw_batch(5)), reduction="none")
    assert losses.shape == (5,)


def test_shortcut_trains_with_one_encoding_and_round_trips(make_policy, tmp_path):
    policy, pre, _ = make_policy(method="shortcut", shortcut_map_fraction=0.5)
    counts = _count_calls(policy)
    batch = pre(raw_batch(4))
    loss, logs = policy.forward(batch)
    loss.backward()
    # self-distillation: 8 no-grad teacher steps at d_min = 1/8 (shortcut_grid) on the map rows, then one gradient pass
    assert counts["encode"] == 1 and counts["step"][:8] == [round(1 / 8, 4)] * 8 and len(counts["step"]) == 9
    assert {"loss_flow", "loss_map"} <= set(logs) and policy.phase is None
    assert all(p.grad is not None for n, p in policy.named_parameters() if "step_mlp.2" in n)
    policy.update()
    policy.save_pretrained(tmp_path)
    loaded = CFVLAPolicy.from_pretrained(tmp_path)
    policy.eval()
    eval_batch = pre(raw_batch(2, with_actions=False))
    noise = torch.randn(2, CHUNK, 2)
    expected = policy.predict_action_chunk(eval_batch, noise=noise)
    torch.testing.assert_close(loaded.predict_action_chunk(eval_batch, noise=noise), expected, rtol=0, atol=0)


def test_shortcut_steps_can_change_at_evaluation_on_one_checkpoint(make_policy, tmp_path):
    from lerobot.configs.policies import PreTrainedConfig

    policy, _, _ = make_policy(method="shortcut")
    policy.save_pretrained(tmp_path)
    for k in (1, 4):
        config = PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=[f"--num_inference_steps={k}"])
        assert CFVLAPolicy.from_pretrained(tmp_path, config=config).method.num_evaluations() == k
    with pytest.raises(Exception) as error:  # draccus wraps the config's ValueError
        PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=["--num_inference_steps=3"])
    assert "--policy.num_inference_steps=2" in str(error.value.__cause__)


def test_flow_checkpoint_initialises_a_shortcut_policy_that_must_train_first(make_policy, tmp_path, caplog):
    import logging

    from lerobot.configs.policies import PreTrainedConfig

    flow, pre, _ = make_policy(method="flow")
    for _ in range(5):
        flow.update()
    flow.save_pretrained(tmp_path)
    config = PreTrainedConfig.from_pretrained(
        tmp_path, cli_overrides=["--method=shortcut", "--num_inference_steps=2"]
    )
    with caplog.at_level(logging.INFO, logger="lerobot_policy_cfvla"):
        student = CFVLAPolicy.from_pretrained(tmp_path, config=config)
    assert "method=flow checkpoint" in caplog.text and "step_mlp.2.weight (zeros)" in caplog.text
    assert student.trained_steps == 0
    for name, tensor in flow.state_dict().items():
        if name != "model.trained_steps":
            assert torch.equal(tensor, student.state_dict()[name]), name
    batch = pre(raw_batch(2, with_actions=False))
    with pytest.raises(RuntimeError, match="has not been trained"):
        student.predict_action_chunk(batch)
    student.update()
    # zero-initialised step embedding: before any real update the student is the flow model at NFE 2
    noise = torch.randn(2, CHUNK, 2)
    flow.eval()
    flow.method = make_method(
        PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=["--num_inference_steps=2"])
    )
    torch.testing.assert_close(
        student.predict_action_chunk(batch, noise=noise), flow.predict_action_chunk(batch, noise=noise)
    )
    # a CF checkpoint's log-variance head is dropped and logged; other mismatches stay errors
    cf, _, _ = make_policy(method="cf")
    cf.save_pretrained(tmp_path / "cf")
    config = PreTrainedConfig.from_pretrained(
        tmp_path / "cf", cli_overrides=["--method=shortcut", "--num_inference_steps=2"]
    )
    with caplog.at_level(logging.INFO, logger="lerobot_policy_cfvla"):
        CFVLAPolicy.from_pretrained(tmp_path / "cf", config=config)
    assert "dropped model.backbone.log_var_head" in caplog.text
    config.lite_dim = 64
    with pytest.raises(ValueError, match="lite_dim=64"):
        CFVLAPolicy.from_pretrained(tmp_path / "cf", config=config)


def test_shortcut_distils_from_a_flow_checkpoint_teacher_kept_out_of_the_state_dict(make_policy, tmp_path):
    flow, pre, _ = make_policy(method="flow")
    flow.save_pretrained(tmp_path / "teacher")
    pre.save_pretrained(tmp_path / "teacher")  # its normaliser statistics, compared with the student's
    config = tiny_config(method="shortcut", shortcut_teacher_path=str(tmp_path / "teacher"))
    student = CFVLAPolicy(config, dataset_stats=tiny_stats())
    keys = set(student.state_dict())
    loss, _ = student.forward(pre(raw_batch(4)))
    loss.backward()
    assert student._teacher is not None and set(student.state_dict()) == keys
    assert not any(p.requires_grad for p in student._teacher.parameters())
    torch.testing.assert_close(
        student._teacher.model.backbone.velocity_head.weight, flow.model.backbone.velocity_head.weight
    )
    cf, _, _ = make_policy(method="cf")
    cf.save_pretrained(tmp_path / "cf")
    wrong, _, _ = make_policy(method="shortcut", shortcut_teacher_path=str(tmp_path / "cf"))
    with pytest.raises(ValueError, match="method=flow"):
        wrong.forward(pre(raw_batch(4)))
    other, _, _ = make_policy(method="shortcut", shortcut_teacher_path=str(tmp_path / "none"))
    with pytest.raises(
        FileNotFoundError, match=r"shortcut_teacher_path=.* could not be read \(.*method=flow"
    ):
        other.forward(pre(raw_batch(4)))  # not a directory, and not a hub repo either
    (tmp_path / "empty").mkdir()
    empty, _, _ = make_policy(method="shortcut", shortcut_teacher_path=str(tmp_path / "empty"))
    with pytest.raises(FileNotFoundError, match=r"shortcut_teacher_path=.* has no config\.json"):
        empty.forward(pre(raw_batch(4)))
    # a teacher normalised with other statistics (another dataset) or other features is refused, naming them
    shifted = tiny_stats()
    shifted["action"] = {**shifted["action"], "mean": shifted["action"]["mean"] + 0.5}
    elsewhere = CFVLAPolicy(config, dataset_stats=shifted)
    with pytest.raises(ValueError, match=r"action\.mean differs"):
        elsewhere.forward(pre(raw_batch(4)))
    wider = tiny_config(
        method="shortcut", shortcut_teacher_path=str(tmp_path / "teacher"), lite_max_task_tokens=20
    )
    with pytest.raises(ValueError, match="lite_max_task_tokens"):
        CFVLAPolicy(wider, dataset_stats=tiny_stats()).forward(pre(raw_batch(4)))


def test_a_pi05_style_initialisation_with_fresh_method_parameters_refuses_to_sample_untrained(
    make_policy, tmp_path
):
    """The flow -> shortcut adoption guard also covers a CF checkpoint adopted by a shortcut policy."""
    from lerobot.configs.policies import PreTrainedConfig

    cf, pre, _ = make_policy(method="cf")
    cf.save_pretrained(tmp_path)
    config = PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=["--method=flow"])
    flow = CFVLAPolicy.from_pretrained(tmp_path, config=config)  # flow adds nothing: drops the variance head
    with pytest.raises(RuntimeError, match="has not been trained"):
        flow.predict_action_chunk(pre(raw_batch(2, with_actions=False)))


@pytest.mark.parametrize("method", ["cf", "flow", "shortcut"])
def test_a_nan_in_the_batch_stops_training_naming_the_step_and_the_entry(make_policy, method):
    policy, pre, _ = make_policy(method=method)
    for _ in range(3):
        policy.update()
    batch = pre(raw_batch(4))
    batch["observation.state"][1, 0] = float("nan")
    with pytest.raises(FloatingPointError, match=r"step 3: the loss is NaN.*observation\.state"):
        policy.forward(batch)
    clean = pre(raw_batch(4))
    clean["action"][0, 0, 0] = float("inf")
    with pytest.raises(FloatingPointError, match=r"batch entries with NaN/inf: \['action'\]"):
        policy.forward(clean)
    loss, _ = policy.forward(pre(raw_batch(4)))
    assert torch.isfinite(loss)


def test_checkpoints_load_onto_this_processs_gpu_not_gpu_zero(monkeypatch):
    from lerobot_policy_cfvla.modeling_cfvla import load_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 3)  # rank 3 of an accelerate launch
    assert load_device("cuda") == "cuda:3"
    assert load_device("cuda:1") == "cuda:1" and load_device("cpu") == "cpu"
    assert load_device("mps") == "cpu" and load_device(None) == "cpu"


@pytest.mark.parametrize(
    ("argv", "steps_after"),
    [
        (["/venv/bin/lerobot-train", "--policy.path=ckpt", "--steps=50"], 0),  # fine-tuning: a new run
        (["/venv/bin/lerobot-train", "--config_path=ckpt/train_config.json", "--resume=true"], 3),
        (["python", "my_own_loop.py"], 3),  # the Python API keeps the saved counter
        (["lerobot-train", "--config_path=@resumed"], 3),  # a train_config.json saying resume: true
        (["lerobot-train", "--config_path=@resumed", "--resume=false"], 0),  # the command line wins
    ],
)
def test_fine_tuning_restarts_the_step_counter_and_resuming_keeps_it(
    make_policy, tmp_path, monkeypatch, argv, steps_after
):
    import sys

    policy, _, _ = make_policy(phase1_steps=2)
    for _ in range(3):
        policy.update()
    policy.save_pretrained(tmp_path)
    loaded = CFVLAPolicy.from_pretrained(tmp_path)
    assert loaded.trained_steps == 3
    resumed = tmp_path / "train_config.json"
    resumed.write_text('{"resume": true, "steps": 10}')
    monkeypatch.setattr(sys, "argv", [a.replace("@resumed", str(resumed)) for a in argv])
    loaded.train()
    assert loaded.trained_steps == steps_after
    loaded.train()  # only the first switch to training settles it
    assert loaded.trained_steps == steps_after


def test_a_run_that_ends_in_phase_one_is_warned_about_and_the_saved_config_names_the_phase(
    make_policy, tmp_path, monkeypatch, caplog
):
    import json
    import logging
    import sys

    policy, _, _ = make_policy(phase1_steps=5)
    monkeypatch.setattr(sys, "argv", ["lerobot-train", "--policy.type=cfvla", "--steps=5"])
    with caplog.at_level(logging.WARNING, logger="lerobot_policy_cfvla"):
        policy.train()
    assert (
        "within CF's Phase I warm-up (phase1_steps=5)" in caplog.text
        and "--policy.phase1_steps" in caplog.text
    )
    policy.update()
    policy.save_pretrained(tmp_path / "phase1")
    assert json.loads((tmp_path / "phase1" / "config.json").read_text())["trained_phase"] == 1
    for _ in range(4):  # exactly phase1_steps steps: every one of them in Phase I
        policy.update()
    assert policy.trained_steps == 5 and policy.trained_phase == 1
    policy.save_pretrained(tmp_path / "boundary")
    assert json.loads((tmp_path / "boundary" / "config.json").read_text())["trained_phase"] == 1
    policy.update()
    policy.save_pretrained(tmp_path / "phase2")
    assert json.loads((tmp_path / "phase2" / "config.json").read_text())["trained_phase"] == 2
    caplog.clear()
    longer, _, _ = make_policy(phase1_steps=5)
    monkeypatch.setattr(sys, "argv", ["lerobot-train", "--policy.type=cfvla", "--steps=6"])
    with caplog.at_level(logging.WARNING, logger="lerobot_policy_cfvla"):
        longer.train()
    assert "Phase I" not in caplog.text


def test_an_override_of_a_setting_the_saved_processors_hold_is_refused_not_ignored(
    make_policy, tmp_path, monkeypatch
):
    import sys

    from lerobot.configs.policies import PreTrainedConfig

    policy, _, _ = make_policy()
    policy.save_pretrained(tmp_path)
    assert CFVLAPolicy.from_pretrained(tmp_path, config=PreTrainedConfig.from_pretrained(tmp_path))
    mapping = '--normalization_mapping={"ACTION": "MIN_MAX"}'
    for override in ("--task_when_missing=Push the block", mapping):
        config = PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=[override])
        with pytest.raises(ValueError, match=r"saved processors.*policy_preprocessor\.json"):
            CFVLAPolicy.from_pretrained(tmp_path, config=config)
    # lerobot-train applies normalization_mapping to reloaded processors (their norm_map): allowed there
    monkeypatch.setattr(sys, "argv", ["lerobot-train", f"--policy.path={tmp_path}"])
    config = PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=[mapping])
    assert (
        CFVLAPolicy.from_pretrained(tmp_path, config=config).config.normalization_mapping["ACTION"].value
        == "MIN_MAX"
    )


def test_a_checkpoint_of_exactly_phase1_steps_samples_as_the_phase_one_model_it_is(make_policy):
    policy, pre, _ = make_policy(phase1_steps=2)
    for _ in range(2):
        policy.update()
    policy.eval()
    batch = pre(raw_batch(2, with_actions=False))
    noise = torch.randn(2, CHUNK, 2)
    expert = policy.model.backbone.expert(policy.model.backbone.encode(batch))

    def seeded(sample, *args):
        torch.manual_seed(3)  # the coarse posterior sample draws its own noise
        return sample(*args)

    as_phase1 = seeded(policy.method.sample, expert, noise, 1)
    assert not torch.allclose(as_phase1, seeded(policy.method.sample, expert, noise, 2))
    torch.testing.assert_close(
        seeded(lambda b: policy.predict_action_chunk(b, noise=noise), batch), as_phase1
    )
    assert (
        policy.trained_phase == 1 and policy.phase == 2
    )  # trained in Phase I; the next step would be Phase II


def test_frames_of_another_size_than_in_training_are_warned_about_once(make_policy, caplog):
    policy, pre, _ = make_policy()
    batch = pre(raw_batch(2, with_actions=False))
    with caplog.at_level(logging.WARNING, logger="lerobot_policy_cfvla.modeling_cfvla"):
        policy.predict_action_chunk(batch)
    assert "trained on" not in caplog.text  # the training size: no warning
    policy, pre, _ = make_policy()
    batch = pre(raw_batch(2, with_actions=False))
    batch["observation.image"] = torch.nn.functional.interpolate(batch["observation.image"], size=(48, 40))
    with caplog.at_level(logging.WARNING, logger="lerobot_policy_cfvla.modeling_cfvla"):
        policy.predict_action_chunk(batch)
        policy.predict_action_chunk(batch)
    assert (
        caplog.text.count("observation.image frames are 48x40, but this checkpoint was trained on 32x32") == 1
    )


def _train_steps(policy, pre, steps: int) -> None:
    """Take optimizer steps as lerobot-train does (loss, step, update())."""
    optimizer = torch.optim.SGD(policy.parameters(), lr=0.05)
    policy.train()
    for seed in range(steps):
        loss, _ = policy.forward(pre(raw_batch(4, seed=seed)))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        policy.update()


def _sample(policy, batch, seed: int = 7):
    torch.manual_seed(seed)
    return policy.predict_action_chunk(batch)


@pytest.mark.parametrize("method", ["flow", "shortcut"])
def test_ema_samples_with_the_average_and_trains_and_saves_the_trained_weights(make_policy, tmp_path, method):
    from lerobot.configs.policies import PreTrainedConfig

    policy, pre, _ = make_policy(method=method, ema_decay=0.5)
    _train_steps(policy, pre, 4)
    trained = {k: v.clone() for k, v in policy.model.backbone.state_dict().items()}
    ema = policy.model.ema
    averages = {name: ema.get_buffer(name.replace(".", "__")).clone() for name in ema.names}
    assert any(not torch.equal(trained[n], averages[n]) for n in ema.names)
    batch = pre(raw_batch(2, with_actions=False))
    policy.eval()
    for name in ema.names:  # evaluation mode holds the average
        torch.testing.assert_close(policy.model.backbone.get_parameter(name).detach(), averages[name])
    sampled = _sample(policy, batch)
    # saving in evaluation mode writes the trained weights as the weights, and the average beside them
    policy.save_pretrained(tmp_path)
    saved = policy.state_dict()
    for name in ema.names:
        torch.testing.assert_close(saved[f"model.backbone.{name}"], trained[name])
        torch.testing.assert_close(saved[f"model.ema.{name.replace('.', '__')}"], averages[name])
    loaded = CFVLAPolicy.from_pretrained(tmp_path)
    torch.testing.assert_close(_sample(loaded, batch), sampled, rtol=0, atol=0)
    # training mode puts the trained weights back (what the optimizer steps)
    policy.train()
    for name, value in policy.model.backbone.state_dict().items():
        torch.testing.assert_close(value, trained[name])
    # the same checkpoint without the EMA samples with the trained weights
    config = PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=["--ema_decay=null"])
    raw = CFVLAPolicy.from_pretrained(tmp_path, config=config)
    assert raw.model.ema is None
    without = _sample(raw, batch)
    assert not torch.allclose(without, sampled, atol=1e-4)
    policy.eval()
    with policy.model.trained_weights():
        torch.testing.assert_close(_sample(policy, batch), without, rtol=0, atol=1e-6)


def test_ema_continues_on_resume_and_restarts_on_fine_tuning(make_policy, tmp_path, monkeypatch):
    import sys

    policy, pre, _ = make_policy(ema_decay=0.9)
    _train_steps(policy, pre, 3)
    policy.save_pretrained(tmp_path)
    resumed = tmp_path / "train_config.json"
    resumed.write_text('{"resume": true, "steps": 10}')
    monkeypatch.setattr(sys, "argv", ["lerobot-train", f"--config_path={resumed}", "--resume=true"])
    loaded = CFVLAPolicy.from_pretrained(tmp_path)
    loaded.train()
    assert int(loaded.model.ema.updates) == 3
    monkeypatch.setattr(sys, "argv", ["lerobot-train", f"--policy.path={tmp_path}"])
    tuned = CFVLAPolicy.from_pretrained(tmp_path)
    tuned.train()
    assert int(tuned.model.ema.updates) == 0 and tuned.trained_steps == 0


def test_a_checkpoint_without_ema_loaded_with_one_samples_with_its_weights_until_trained(
    make_policy, tmp_path, caplog
):
    from lerobot.configs.policies import PreTrainedConfig

    policy, pre, _ = make_policy()
    _train_steps(policy, pre, 2)
    policy.eval()
    policy.save_pretrained(tmp_path)
    config = PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=["--ema_decay=0.99"])
    with caplog.at_level(logging.WARNING):
        loaded = CFVLAPolicy.from_pretrained(tmp_path, config=config)
    assert "holds no EMA" in caplog.text and not loaded.model.ema.ready
    batch = pre(raw_batch(2, with_actions=False))
    torch.testing.assert_close(_sample(loaded, batch), _sample(policy, batch), rtol=0, atol=0)


def test_ema_refuses_a_peft_run(make_policy):
    policy, _, _ = make_policy(ema_decay=0.99)
    with pytest.raises(ValueError, match=r"ema_decay.*--peft"):
        policy.wrap_with_peft()


@pytest.mark.parametrize(("saved", "new"), [("mip", "flow"), ("flow", "shortcut")])
def test_fine_tuning_into_another_method_restarts_the_ema_from_the_trained_weights(
    make_policy, tmp_path, monkeypatch, saved, new
):
    import sys

    from lerobot.configs.policies import PreTrainedConfig

    policy, pre, _ = make_policy(method=saved, ema_decay=0.9)
    _train_steps(policy, pre, 3)
    trained = {k: v.clone() for k, v in policy.model.backbone.state_dict().items()}
    policy.save_pretrained(tmp_path)
    monkeypatch.setattr(sys, "argv", ["lerobot-train", f"--policy.path={tmp_path}", f"--policy.method={new}"])
    overrides = [f"--method={new}", *(["--num_inference_steps=2"] if new == "shortcut" else [])]
    config = PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=overrides)
    adopted = CFVLAPolicy.from_pretrained(tmp_path, config=config)
    assert int(adopted.model.ema.updates) == 0 and not adopted.model.ema.swapped
    for name, value in adopted.model.backbone.state_dict().items():
        if name in trained:
            torch.testing.assert_close(value, trained[name])  # the trained weights, not the average
    adopted.train()
    adopted.update()
    for name in adopted.model.ema.names:  # the restarted average is a copy of the weights it starts from
        torch.testing.assert_close(
            adopted.model.ema.get_buffer(name.replace(".", "__")), adopted.model.backbone.get_parameter(name)
        )


def test_a_load_through_a_parent_module_keeps_weights_and_average_in_their_places(make_policy):
    policy, pre, _ = make_policy(ema_decay=0.5)
    _train_steps(policy, pre, 3)
    state = {k: v.clone() for k, v in policy.state_dict().items()}
    policy.eval()  # the average is in the weights now
    parent = torch.nn.ModuleDict({"policy": policy})
    parent.load_state_dict({f"policy.{k}": v for k, v in state.items()})
    assert policy.model.ema.swapped  # still sampling with the average
    policy.train()
    for key, value in policy.state_dict().items():
        torch.testing.assert_close(value, state[key])
    weights = dict(policy.named_parameters())
    for key, value in state.items():
        if key in weights:
            torch.testing.assert_close(weights[key].detach(), value)


def test_a_teacher_trained_with_an_ema_teaches_with_its_average(make_policy, tmp_path):
    from lerobot_policy_cfvla.teacher import load_teacher

    flow, pre, _ = make_policy(method="flow", ema_decay=0.5)
    _train_steps(flow, pre, 3)
    flow.save_pretrained(tmp_path / "teacher")
    pre.save_pretrained(tmp_path / "teacher")
    ema = flow.model.ema
    averages = {name: ema.get_buffer(name.replace(".", "__")).clone() for name in ema.names}
    config = tiny_config(method="shortcut", shortcut_teacher_path=str(tmp_path / "teacher"), ema_decay=0.5)
    teacher = load_teacher(config, torch.device("cpu"), tiny_stats())
    assert teacher.model.ema is None  # the trained copy is freed
    for name, value in averages.items():
        torch.testing.assert_close(teacher.model.backbone.get_parameter(name).detach(), value)


# a shortcut policy whose own targets come from its EMA, three of four rows on flow-map targets
EMA_TARGETS = {
    "method": "shortcut",
    "num_inference_steps": 2,
    "shortcut_map_fraction": 0.75,
    "ema_decay": 0.5,
    "shortcut_ema_targets": True,
}


def test_shortcut_ema_targets_are_the_averaged_networks_own_targets(make_policy):
    from lerobot_policy_cfvla.methods.shortcut import consistency_target
    from lerobot_policy_cfvla.teacher import rows_of

    policy, pre, _ = make_policy(**EMA_TARGETS, shortcut_targets="consistency")
    _train_steps(policy, pre, 3)  # an average that differs from the trained weights
    recorded = {}
    original = policy.method._targets

    def recording(expert, x_t, t, d, rows, teacher, average):
        recorded.update(x_t=x_t, t=t, d=d, rows=rows, out=original(expert, x_t, t, d, rows, teacher, average))
        return recorded["out"]

    policy.method._targets = recording
    batch = pre(raw_batch(4, seed=11))
    loss, _ = policy.forward(batch)
    loss.backward()
    assert not policy.model.ema.swapped  # the trained weights are back for the backward pass and the step
    backbone = policy.model.backbone

    def own_targets():
        with torch.no_grad():
            expert = backbone.expert(backbone.encode(rows_of(batch, recorded["rows"], 4)))
            return consistency_target(expert, recorded["x_t"], recorded["t"], recorded["d"])

    trained_targets = own_targets()
    policy.eval()  # the average in the weights
    torch.testing.assert_close(recorded["out"], own_targets(), rtol=1e-5, atol=1e-6)
    assert not torch.allclose(recorded["out"], trained_targets, atol=1e-4)
    without, _, _ = make_policy(method="shortcut", num_inference_steps=2, shortcut_ema_targets=True)
    with pytest.raises(ValueError, match="ema_decay is unset"):
        without.forward(pre(raw_batch(4)))


def test_ema_targets_leave_batchnorm_statistics_to_the_gradient_pass(make_policy):
    policy, pre, _ = make_policy(**EMA_TARGETS, lite_vision_encoder="resnet18")
    norms = [m for m in policy.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert norms
    policy.train()
    policy.forward(
        pre(raw_batch(4))
    )  # the first step: nothing averaged yet, the trained weights make the targets
    assert all(int(m.num_batches_tracked) == 1 for m in norms)
    policy.update()
    policy.forward(pre(raw_batch(4, seed=1)))  # now through the average
    assert all(int(m.num_batches_tracked) == 2 and m.training for m in norms)


def test_a_kept_average_survives_a_later_load(make_policy):
    policy, pre, _ = make_policy(ema_decay=0.5)
    _train_steps(policy, pre, 2)
    policy.eval()
    state = {k: v for k, v in policy.state_dict().items() if not k.startswith("model.ema.")}
    policy.model.keep_only_average()
    policy.load_state_dict(state)  # the load hooks have no average to move any more
    assert policy.model.ema is None


def test_a_checkpoint_saved_with_another_backbones_sizes_loads_once_they_are_reset(tmp_path):
    """Older versions saved lite sizes in a pi05 config.json (unused): refused, then loadable with the named reset."""
    import json

    from helpers import tiny_pi05_config
    from lerobot.configs.policies import PreTrainedConfig

    CFVLAPolicy(tiny_pi05_config()).save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    (tmp_path / "config.json").write_text(json.dumps({**saved, "lite_dim": 32}))
    with pytest.raises(Exception) as refused:
        PreTrainedConfig.from_pretrained(tmp_path)
    message = str(refused.value.__cause__ or refused.value)
    assert "lite_dim=32: settings of backbone=lite" in message and "--policy.lite_dim=192" in message
    config = PreTrainedConfig.from_pretrained(tmp_path, cli_overrides=["--lite_dim=192"])
    assert (
        CFVLAPolicy.from_pretrained(tmp_path, config=config).config.lite_dim == 192
    )  # not structural for pi05
    with pytest.raises(ValueError, match=r"other network sizes.*pi05_vlm_depth=1 \(saved: 2\)"):
        CFVLAPolicy.from_pretrained(tmp_path, config=tiny_pi05_config(pi05_vlm_depth=1))  # its own sizes are
