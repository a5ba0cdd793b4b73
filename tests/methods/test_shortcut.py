import math

import pytest
import torch
from helpers import OracleExpert

from lerobot_policy_cfvla.methods import Prediction, ShortcutMethod, ShortcutSettings
from lerobot_policy_cfvla.methods.shortcut import (
    consistency_target,
    distillation_target,
    sample_map_steps,
    step_sizes,
)


class StepOracle(OracleExpert):
    """The straight-path oracle, accepting (and recording) a step size and a row selection."""

    def __init__(self, target, rows=None, steps=None):
        super().__init__(target)
        self.steps = [] if steps is None else steps
        self.row_index = rows

    def __call__(self, x, t, d=None):
        self.steps.append(None if d is None else round(float(d[0]), 6))
        target = self.target
        self.target = target if self.row_index is None else target[self.row_index]
        try:
            return super().__call__(x, t)
        finally:
            self.target = target

    def rows(self, index):
        sub = StepOracle(self.target[index], steps=self.steps)
        sub.calls = self.calls
        return sub


class LinearExpert:
    """``s(x, t, d) = x * (1 + d) + t`` (a hand-computable expert that depends on d)."""

    def __call__(self, x, t, d=None):
        d = torch.zeros_like(t) if d is None else d
        return Prediction(velocity=x * (1 + d)[:, None, None] + t[:, None, None])

    def rows(self, index):
        return self


class _StepRecorder:
    """An expert that records every row's step size d of each call."""

    def __init__(self):
        self.seen = []

    def __call__(self, x, t, d=None):
        self.seen.append(d.tolist())
        return Prediction(velocity=torch.zeros_like(x))

    def rows(self, index):
        return self


def _target(seed=0, batch=4):
    return torch.randn(batch, 8, 2, generator=torch.Generator().manual_seed(seed))


def test_consistency_target_is_two_half_steps_by_hand():
    x, t, d = torch.randn(3, 8, 2), torch.tensor([1.0, 0.5, 0.25]), torch.tensor([1.0, 0.5, 0.25])
    got = consistency_target(LinearExpert(), x, t, d)
    for i in range(3):
        h = float(d[i]) / 2
        first = x[i] * (1 + h) + float(t[i])
        x_mid = x[i] - h * first
        second = x_mid * (1 + h) + (float(t[i]) - h)
        torch.testing.assert_close(got[i], (first + second) / 2)


def test_distillation_target_integrates_the_teacher_by_hand():
    x, t, d = torch.randn(2, 8, 2), torch.tensor([1.0, 0.5]), torch.tensor([1.0, 0.25])
    teacher = LinearExpert()
    got = distillation_target(lambda x, t: teacher(x, t).velocity, x, t, d, steps=4)
    for i in range(2):
        h, xi = float(d[i]) / 4, x[i].clone()
        for k in range(4):
            xi = xi - h * (xi + float(t[i]) - k * h)
        torch.testing.assert_close(got[i], (x[i] - xi) / float(d[i]))


def test_targets_carry_no_gradient():
    net = torch.nn.Linear(2, 2)

    def expert(x, t, d=None):
        return Prediction(velocity=net(x))

    x = torch.randn(3, 8, 2)
    t = d = torch.full((3,), 0.5)
    assert not consistency_target(expert, x, t, d).requires_grad
    assert not distillation_target(lambda x, t: expert(x, t).velocity, x, t, d, 3).requires_grad


@pytest.mark.parametrize("targets", ["consistency", "distill"])
def test_loss_vanishes_for_the_exact_flow_map(targets):
    """On a straight path to a, the exact flow map of every step is the velocity (x - a) / t: zero loss."""
    a = _target(batch=16)
    method = ShortcutMethod(ShortcutSettings(shortcut_targets=targets, shortcut_map_fraction=0.5))
    oracle = StepOracle(a)
    out = method.loss(oracle, a, torch.randn_like(a), torch.ones_like(a))
    torch.testing.assert_close(out.per_sample, torch.zeros(16), rtol=0, atol=1e-5)
    assert {"loss_flow", "loss_map"} <= set(out.logs)
    # one gradient pass over the whole batch (its d: 1/grid on flow rows), then the no-grad target passes
    per_target = 2 if targets == "consistency" else ShortcutSettings().shortcut_teacher_steps
    assert len(oracle.steps) == per_target + 1


def test_loss_equals_hand_computed_terms_for_a_linear_expert():
    a = _target(batch=8)
    noise = torch.randn_like(a)
    method = ShortcutMethod(ShortcutSettings(shortcut_targets="consistency", shortcut_map_fraction=0.5))
    expert = LinearExpert()
    recorded = {}
    original = method._targets

    def recording(expert_, x_t, t, d, rows, teacher, average):
        recorded.update(x_t=x_t, t=t, d=d, rows=rows)
        return original(expert_, x_t, t, d, rows, teacher, average)

    method._targets = recording
    torch.manual_seed(3)
    out = method.loss(expert, a, noise, torch.ones_like(a))
    rows, t_map, d_map = recorded["rows"], recorded["t"], recorded["d"]
    assert len(rows) == 4
    for j, i in enumerate(rows.tolist()):
        t, d = float(t_map[j]), float(d_map[j])
        x_t = t * noise[i] + (1 - t) * a[i]
        h = d / 2
        first = x_t * (1 + h) + t
        second = (x_t - h * first) * (1 + h) + (t - h)
        pred = x_t * (1 + d) + t
        expected = (pred - (first + second) / 2).pow(2).mean()
        torch.testing.assert_close(out.per_sample[i], expected, rtol=1e-5, atol=1e-6)


def test_map_steps_are_powers_of_two_on_their_grid():
    settings = ShortcutSettings(shortcut_grid=16)
    assert step_sizes(settings) == [1.0, 0.5, 0.25, 0.125]
    d, t = sample_map_steps(4000, settings, torch.device("cpu"))
    assert set(d.tolist()) == set(step_sizes(settings))
    multiples = t / d
    torch.testing.assert_close(multiples, multiples.round())
    assert bool((t >= d).all()) and bool((t <= 1.0 + 1e-6).all())


@pytest.mark.parametrize("k", [1, 2, 4])
def test_map_nfe_trains_only_the_step_that_k_step_sampling_takes(k):
    settings = ShortcutSettings(shortcut_grid=16, shortcut_map_nfe=k)
    assert step_sizes(settings) == [1.0 / k]
    d, t = sample_map_steps(4000, settings, torch.device("cpu"))
    assert set(d.tolist()) == {1.0 / k}
    # every start the K-step sampler takes (t = 1, 1 - 1/K, ..., 1/K), and no other
    assert set(torch.round(t * k).int().tolist()) == set(range(1, k + 1))


def test_every_row_on_the_map_with_a_teacher_trains_no_flow_matching_step():
    a = _target(batch=8)
    method = ShortcutMethod(
        ShortcutSettings(shortcut_teacher_path="teacher", shortcut_map_fraction=1.0, shortcut_map_nfe=2)
    )
    torch.manual_seed(0)
    student, teacher_steps = StepOracle(torch.zeros_like(a)), []
    out = method.loss(
        student,
        a,
        torch.randn_like(a),
        torch.ones_like(a),
        teacher=lambda rows: StepOracle(a[rows], steps=teacher_steps),
    )
    assert out.logs["map_rows"] == 8.0 and "loss_flow" not in out.logs
    assert student.steps == [0.5]  # one gradient pass (the oracle records row 0's d)
    recorder = _StepRecorder()
    method.loss(
        recorder, a, torch.randn_like(a), torch.ones_like(a), teacher=lambda rows: StepOracle(a[rows])
    )
    assert recorder.seen == [[0.5] * 8]  # the gradient pass: every row at d = 1/2
    assert len(teacher_steps) == method.s.shortcut_teacher_steps


@pytest.mark.parametrize("k", [1, 2, 4])
def test_k_step_sampling_lands_on_the_target_with_k_calls_of_step_one_over_k(k):
    a = _target()
    oracle = StepOracle(a)
    method = ShortcutMethod(ShortcutSettings(num_inference_steps=k))
    out = method.sample(oracle, torch.randn_like(a))
    torch.testing.assert_close(out, a, rtol=0, atol=1e-5)
    assert oracle.steps == [round(1 / k, 6)] * k and method.num_evaluations() == k
    assert oracle.calls == [round(1 - i / k, 6) for i in range(k)]


def test_distill_with_a_teacher_uses_the_teacher_not_the_student():
    a = _target(batch=8)
    method = ShortcutMethod(ShortcutSettings(shortcut_teacher_path="teacher", shortcut_map_fraction=0.5))
    assert method.needs_teacher
    student = StepOracle(torch.zeros_like(a))  # a wrong student: the targets must not come from it
    asked = []

    def teacher(rows):
        asked.append(rows.clone())
        return StepOracle(a[rows])

    out = method.loss(student, a, torch.randn_like(a), torch.ones_like(a), teacher=teacher)
    assert len(asked) == 1 and len(asked[0]) == 4
    assert len(student.steps) == 1  # only the gradient pass
    map_rows = asked[0]
    # on the map rows the target is the teacher's exact flow map, so the wrong student has a loss there
    assert bool((out.per_sample[map_rows] > 0).all())
    with pytest.raises(RuntimeError, match="teacher"):
        method.loss(student, a, torch.randn_like(a), torch.ones_like(a))


@pytest.mark.parametrize("targets", ["consistency", "distill"])
def test_ema_targets_come_from_the_averaged_network_not_the_trained_one(targets):
    a = _target(batch=8)
    settings = ShortcutSettings(
        shortcut_targets=targets, shortcut_map_fraction=0.5, shortcut_ema_targets=True
    )
    method = ShortcutMethod(settings)
    assert method.needs_average and not method.needs_teacher
    trained = StepOracle(torch.zeros_like(a))  # wrong trained weights: the targets must not come from them
    asked = []

    def average(rows):
        asked.append(rows.clone())
        return StepOracle(a[rows])  # the average is the exact flow map

    out = method.loss(trained, a, torch.randn_like(a), torch.ones_like(a), average=average)
    assert len(asked) == 1 and len(trained.steps) == 1  # the trained network ran the gradient pass only
    assert bool((out.per_sample[asked[0]] > 0).all())
    assert not ShortcutMethod(
        ShortcutSettings(shortcut_teacher_path="t", shortcut_ema_targets=True)
    ).needs_average


def test_flow_rows_are_trained_at_the_smallest_step():
    a = _target(batch=6)
    oracle = StepOracle(a)
    ShortcutMethod(ShortcutSettings(shortcut_map_fraction=0.0, shortcut_grid=64)).loss(
        oracle, a, torch.randn_like(a), torch.ones_like(a)
    )
    assert oracle.steps == [round(1 / 64, 6)]
    assert math.isclose(ShortcutMethod(ShortcutSettings(shortcut_grid=64)).min_step, 1 / 64)


def test_map_rows_keep_the_configured_share_at_any_batch_size():
    from lerobot_policy_cfvla.methods.shortcut import map_rows_count

    torch.manual_seed(0)
    counts = [map_rows_count(1, 0.5, torch.device("cpu")) for _ in range(2000)]
    assert set(counts) == {0, 1} and abs(sum(counts) / 2000 - 0.5) < 0.05  # batch 1: half of the steps
    assert (
        map_rows_count(8, 0.5, torch.device("cpu")) == 4 and map_rows_count(4, 0.0, torch.device("cpu")) == 0
    )


def test_logs_name_only_the_terms_the_batch_had():
    a = _target(batch=1)
    method = ShortcutMethod(ShortcutSettings(shortcut_map_fraction=0.0))
    logs = method.loss(StepOracle(a), a, torch.randn_like(a), torch.ones_like(a)).logs
    assert "loss_map" not in logs and logs["map_rows"] == 0.0 and "loss_flow" in logs
