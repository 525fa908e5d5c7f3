"""Growing a trained network: the deeper one starts as the same function, and a network of
another shape is refused with a message naming both."""

import pytest
import torch

from ckboo.data.nco_family import nco_family_instance
from ckboo.nco.decode import collate, rollouts
from ckboo.nco.model import NcoConfig, grow_from, make_policy
from ckboo.nco.reduced import Problem, Reduced, step_tokens


@pytest.mark.parametrize("decoder", ["heavy", "light"])
def test_a_grown_network_is_the_same_function(decoder):
    torch.manual_seed(0)
    small = make_policy(NcoConfig(dim=16, heads=2, layers=2, ffn=16, window=16, decoder=decoder))
    for p in small.parameters():  # away from the initialization, so zeros cannot hide anything
        p.data.add_(0.1 * torch.randn_like(p))
    big = make_policy(NcoConfig(dim=16, heads=2, layers=4, ffn=16, window=16, decoder=decoder))
    grow_from(big, small)
    small.eval(), big.eval()
    inst = nco_family_instance(8)
    assert rollouts(big, inst, starts=3) == rollouts(small, inst, starts=3)
    if decoder == "heavy":
        red = Reduced(Problem.of(inst), [int(inst.beam_nodes[0])])
        batch = collate([step_tokens(red, red.window(16))])
        with torch.no_grad():
            torch.testing.assert_close(big(*batch), small(*batch))


def test_growing_into_another_shape_is_refused():
    small = make_policy(NcoConfig(dim=16, heads=2, layers=2, ffn=16))
    with pytest.raises(ValueError, match="dim.*must match"):
        grow_from(make_policy(NcoConfig(dim=32, heads=2, layers=2, ffn=16)), small)
    with pytest.raises(ValueError, match="layers may only grow"):
        grow_from(make_policy(NcoConfig(dim=16, heads=2, layers=1, ffn=16)), small)
