import pytest
import torch
from torch import nn

from lerobot_policy_cfvla.ema import WARMUP_STEPS, WeightAverage


def _net() -> nn.Module:
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 4), nn.Linear(4, 2))
    net[0].bias.requires_grad_(False)  # untracked: not trained
    return net


def test_the_average_follows_its_equation_with_the_warm_up():
    net = _net()
    ema = WeightAverage(net, decay=0.5)
    assert ema.names == ["0.weight", "1.weight", "1.bias"]
    expected = {name: net.get_parameter(name).detach().clone() for name in ema.names}
    for n in range(5):
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn_like(p))
        keep = min(0.5, n / (n + WARMUP_STEPS))
        for name in ema.names:
            expected[name] = keep * expected[name] + (1 - keep) * net.get_parameter(name).detach()
        ema.update(net)
    assert int(ema.updates) == 5
    for name in ema.names:
        torch.testing.assert_close(ema.get_buffer(name.replace(".", "__")), expected[name])
    # the first update copied the weights (b_0 = 0): not the initial values
    assert not torch.allclose(expected["0.weight"], _net()[0].weight)


def test_swapping_exchanges_weights_and_averages_and_the_trained_weights_come_back():
    net = _net()
    ema = WeightAverage(net, decay=0.9)
    ema.use_average(net, True)  # nothing averaged yet: stays on the trained weights
    assert not ema.swapped
    ema.update(net)
    with torch.no_grad():
        net[1].weight.add_(1.0)
    trained = net[1].weight.detach().clone()
    average = ema.get_buffer("1__weight").clone()
    parameter = net[1].weight
    ema.use_average(net, True)
    assert ema.swapped and net[1].weight is parameter  # same Parameter (the optimizer's), other storage
    torch.testing.assert_close(net[1].weight.detach(), average)
    with ema.trained_weights(net):
        torch.testing.assert_close(net[1].weight.detach(), trained)
    torch.testing.assert_close(net[1].weight.detach(), average)
    with pytest.raises(RuntimeError, match="training mode"):
        ema.update(net)
    ema.use_average(net, False)
    torch.testing.assert_close(net[1].weight.detach(), trained)


def _moved_from_average() -> tuple[nn.Module, WeightAverage]:
    """A net whose trained weights left their average after its first update."""
    net = _net()
    ema = WeightAverage(net, decay=0.9)
    ema.update(net)
    with torch.no_grad():
        net[1].weight.add_(1.0)
    return net, ema


def test_an_update_counts_as_a_write_so_the_same_storage_comes_back_at_a_new_version():
    net, ema = _moved_from_average()
    parameter = net[1].weight
    ema.use_average(net, True)
    seen = (parameter.data_ptr(), parameter._version, parameter.detach().clone())
    ema.use_average(net, False)
    ema.update(net)  # the average moves in place; the trained weight is not written
    ema.use_average(net, True)
    # the same storage at the same address, with other values: only the version counter can tell a cache so
    assert parameter.data_ptr() == seen[0] and not torch.equal(parameter.detach(), seen[2])
    assert parameter._version != seen[1]


def test_a_swap_between_forward_and_backward_leaves_the_gradients_alone():
    net, ema = _moved_from_average()
    x = torch.randn(5, 3)
    reference = torch.autograd.grad(net(x).square().sum(), net[1].weight)[0]
    loss = net(x).square().sum()
    with ema.holding(net, average=True), torch.no_grad():  # as shortcut_ema_targets' target pass does
        net(x)
    torch.testing.assert_close(torch.autograd.grad(loss, net[1].weight)[0], reference)


def test_low_precision_weights_are_refused():
    net = _net().to(torch.bfloat16)
    with pytest.raises(ValueError, match="float32"):
        WeightAverage(net, decay=0.9)


def test_a_swap_inside_autocast_samples_the_weights_it_swapped_in():
    net = _net()
    ema = WeightAverage(net, decay=0.9)
    ema.update(net)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(torch.randn_like(p))
    x = torch.randn(5, 3)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        net(x)  # autocast caches bf16 casts of the trained weights
        ema.use_average(net, True)
        averaged = net(x)
    with torch.autocast("cpu", dtype=torch.bfloat16, cache_enabled=False):
        expected = net(x)
    torch.testing.assert_close(averaged, expected, rtol=0, atol=0)


def test_sharded_weights_are_refused_at_the_first_update(tmp_path):
    import torch.distributed as dist
    from torch.distributed.device_mesh import init_device_mesh
    from torch.distributed.tensor import distribute_tensor

    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'pg'}", rank=0, world_size=1)
    try:
        net = nn.Linear(3, 4)
        mesh = init_device_mesh("cpu", (1,))
        net.weight = nn.Parameter(distribute_tensor(net.weight.detach(), mesh))
        ema = WeightAverage(net, decay=0.9)
        with pytest.raises(NotImplementedError, match="FSDP"):
            ema.update(net)
    finally:
        dist.destroy_process_group()


def test_weights_of_another_shape_than_their_averages_are_refused():
    net = _net()
    ema = WeightAverage(net, decay=0.9)
    net[1].weight = nn.Parameter(torch.zeros(1, 4))  # e.g. a flat shard of FSDP1
    with pytest.raises(NotImplementedError, match="FSDP"):
        ema.update(net)
