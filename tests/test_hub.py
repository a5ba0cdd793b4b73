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
    assert "cfvla" in (uploaded / "README.md").read_text()
    loaded = CFVLAPolicy.from_pretrained(uploaded)
    assert loaded.trained_steps == 1
    policy.eval()
    batch = pre(raw_batch(1, with_actions=False))
    torch.manual_seed(3)
    expected = policy.predict_action_chunk(batch)
    torch.manual_seed(3)
    torch.testing.assert_close(loaded.predict_action_chunk(batch), expected, rtol=0, atol=0)
