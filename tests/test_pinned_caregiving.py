"""The pinned actions of the tiny caregiving checkpoints under every sampler mode (see
test_pinned_behaviour.py)."""

from test_pinned_behaviour import _caregiving_rollouts, assert_pinned_actions


def test_every_sampler_mode_executes_the_pinned_actions_on_caregiving(tmp_path):
    assert_pinned_actions(_caregiving_rollouts(tmp_path))
