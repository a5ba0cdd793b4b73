"""Pushing to the hub with LeRobot's own code path; only the network calls are replaced (no hub here)."""

import shutil
from types import SimpleNamespace

import torch
from helpers import raw_batch
from huggingface_hub import HfApi, ModelCard
from lerobot.configs.default import DatasetConfig
from lerobot.configs.train import TrainPipelineConfig

from lerobot_policy_cfvla import CFVLAPolicy


def test_push_model_to_hub_uploads_a_loadable_checkpoint(make_policy, tmp_path, monkeypatch):
    uploaded = tmp_path / "hub"
    calls = {}

    def create_repo(self, repo_id, **kwargs):
        calls["create_repo"] = repo_id
        return SimpleNamespace(repo_id=repo_id)

    def upload_folder(self, repo_id, folder_path, allow_patterns=None, **kwargs):
        calls["allow_patterns"] = allow_patterns
        shutil.copytree(folder_path, uploaded)
        return SimpleNamespace(repo_url=SimpleNamespace(url=f"https://huggingface.co/{repo_id}"))

    monkeypatch.setattr(HfApi, "create_repo", create_repo)
    monkeypatch.setattr(HfApi, "upload_folder", upload_folder)
    monkeypatch.setattr(ModelCard, "validate", lambda self, repo_type=None: None)  # posts to the hub

    policy, pre, _ = make_policy(repo_id="someone/cfvla_test", push_to_hub=True)
    policy.update()
    cfg = TrainPipelineConfig(dataset=DatasetConfig(repo_id="local/cfvla_tiny"), policy=policy.config)
    policy.push_model_to_hub(cfg)

    assert calls["create_repo"] == "someone/cfvla_test"
    assert {p.name for p in uploaded.iterdir()} >= {
        "config.json",
        "model.safetensors",
        "README.md",
        "train_config.json",
    }
    assert "pip install lerobot_policy_cfvla==" in (uploaded / "README.md").read_text()  # the plugin's card
    loaded = CFVLAPolicy.from_pretrained(uploaded)
    assert loaded.trained_steps == 1
    policy.eval()
    batch = pre(raw_batch(1, with_actions=False))
    torch.manual_seed(3)
    expected = policy.predict_action_chunk(batch)
    torch.manual_seed(3)
    torch.testing.assert_close(loaded.predict_action_chunk(batch), expected, rtol=0, atol=0)


def _card(policy):
    return policy.generate_model_card("local/cfvla_tiny", "cfvla", None, None)


def test_card_says_what_loading_needs_and_the_method_and_nfe(make_policy, monkeypatch):
    from lerobot_policy_cfvla import __version__

    monkeypatch.setattr(ModelCard, "validate", lambda self, repo_type=None: None)
    policy, _, _ = make_policy(repo_id="someone/cfvla_test")
    card = _card(policy)
    text = str(card)
    assert f"pip install lerobot_policy_cfvla=={__version__}" in text
    assert "# cfvla (cf, NFE 2)" in text and "| Method | `cf` (recipe `paper`) |" in text
    assert card.data.library_name == "lerobot" and card.data.base_model is None
    assert {"cfvla", "cfvla-cf", "lerobot", "robotics"} <= set(card.data.tags)
    assert "random initialisation" in text and "--policy.path=someone/cfvla_test" in text
    flow, _, _ = make_policy(method="flow", num_inference_steps=10)
    assert "# cfvla (flow, NFE 10)" in str(_card(flow))
    assert "Sampled weights" not in text
    averaged, _, _ = make_policy(ema_decay=0.99)
    averaged.update()
    assert "EMA of the trained weights (`ema_decay=0.99`, 1 steps averaged)" in str(_card(averaged))


def test_card_names_the_pi05_checkpoint_it_started_from(tmp_path, monkeypatch):
    from helpers import save_tiny_lerobot_pi05, tiny_pi05_config

    monkeypatch.setattr(ModelCard, "validate", lambda self, repo_type=None: None)
    base = save_tiny_lerobot_pi05(tmp_path / "my_pi05_base")
    policy = CFVLAPolicy(tiny_pi05_config(pi05_weights=str(base)))
    card = _card(policy)
    assert card.data.base_model is None  # a local directory is not a hub repo
    assert "a local pi0.5 checkpoint (`my_pi05_base`)" in str(card)
    policy.config.pi05_weights = "lerobot/pi05_base"  # as saved by a run that started from the hub
    card = _card(policy)
    assert card.data.base_model == "lerobot/pi05_base"
    assert "[lerobot/pi05_base](https://huggingface.co/lerobot/pi05_base) (pi0.5)" in str(card)
    assert "--policy.backbone=pi05 --policy.pi05_weights=lerobot/pi05_base" in str(card)


def test_card_of_a_fine_tuned_checkpoint_names_the_checkpoint_it_started_from(make_policy, monkeypatch):
    monkeypatch.setattr(ModelCard, "validate", lambda self, repo_type=None: None)
    policy, _, _ = make_policy(method="shortcut")
    policy.config.pretrained_path = (
        "someone/cfvla_flow"  # as lerobot-train --policy.path=someone/cfvla_flow sets it
    )
    card = _card(policy)
    assert card.data.base_model == "someone/cfvla_flow"
    assert "[someone/cfvla_flow](https://huggingface.co/someone/cfvla_flow) (cfvla)" in str(card)
    assert "random initialisation" not in str(card)
