"""Chunked execution: predict_action_chunk from a single frame, and real-time chunking (RTC) by
inpainting the previous chunk's left-over (lerobot-rollout --inference.type=rtc)."""

from __future__ import annotations

import pytest
import torch
from conftest import ACTION_DIM, random_batch, tiny_config
from lerobot.configs import RTCAttentionSchedule
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.rollout.inference.rtc import supports_rtc_inference

from lerobot_fdp.policy.modeling_fdp import FDPPolicy

OBS_KEYS = ("observation.state", "observation.environment_state", "observation.images.top")
TOLERANCE = 1e-5  # committed actions against the left-over, in normalised action units


def policy_with_weights(**config):
    """A tiny FDP policy with non-trivial weights (no layer left at its zero init), in eval mode."""
    torch.manual_seed(0)
    policy = FDPPolicy(tiny_config(priority="prop>vision,env-state", **config))
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return policy.eval()


def single_frame(seed=0, batch_size=1):
    return {key: value[:, -1] for key, value in random_batch(batch_size=batch_size, seed=seed).items() if key in OBS_KEYS}


def noise(policy, batch_size=1, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch_size, policy.config.horizon, ACTION_DIM, generator=g)


def test_a_single_frame_stands_for_the_whole_observation_window():
    policy = policy_with_weights()
    frame = single_frame()
    window = {key: value.unsqueeze(1).expand(-1, policy.config.n_obs_steps, *value.shape[1:]) for key, value in frame.items()}
    chunk = policy.predict_action_chunk(frame, noise=noise(policy))
    assert chunk.shape == (1, policy.config.n_action_steps, ACTION_DIM)
    assert torch.equal(chunk, policy.predict_action_chunk(window, noise=noise(policy)))


def test_predict_action_chunk_reads_its_batch_not_the_select_action_history():
    """After select_action has queued observations, a direct call (LeRobot's RTC and async paths)
    still acts on the frame it is given."""
    policy = policy_with_weights()
    fresh = policy.predict_action_chunk(single_frame(seed=2), noise=noise(policy))
    policy.select_action(single_frame(seed=3))
    assert torch.equal(policy.predict_action_chunk(single_frame(seed=2), noise=noise(policy)), fresh)


def test_lerobot_rollout_accepts_fdp_for_rtc():
    assert supports_rtc_inference(policy_with_weights())


@pytest.mark.parametrize("composition", ["blockwise", "output"])
@pytest.mark.parametrize("delay", [0, 1, 3])
def test_the_committed_actions_equal_the_left_over(tmp_path, composition, delay):
    """The new chunk's first ``inference_delay`` actions are the previous chunk's left-over (to
    TOLERANCE); the guided ones after them move towards it; without a left-over nothing changes."""
    torch.manual_seed(0)
    base = policy_with_weights()
    base.save_pretrained(tmp_path / "base")
    policy = FDPPolicy(
        tiny_config(priority="prop>vision,env-state", phase="residual", composition=composition, base_path=str(tmp_path / "base"))
    )
    with torch.no_grad():
        for p in policy.model.residual.parameters():
            p.add_(0.05 * torch.randn_like(p))
    policy.eval()
    policy.config.rtc_config = RTCConfig(execution_horizon=6, prefix_attention_schedule=RTCAttentionSchedule.LINEAR)
    frame = single_frame(seed=4)
    previous = policy.predict_action_chunk(single_frame(seed=5), noise=noise(policy, seed=7))[0]  # (8, A)
    left_over = previous[2:]  # 2 actions executed since: 6 left
    plain = policy.predict_action_chunk(frame, noise=noise(policy))[0]
    guided = policy.predict_action_chunk(frame, noise=noise(policy), inference_delay=delay, prev_chunk_left_over=left_over)[0]
    assert guided.shape == plain.shape == (policy.config.n_action_steps, ACTION_DIM)
    assert (plain[:6] - left_over).abs().max() > 0.1  # the two observations ask for different chunks
    if delay:
        assert (guided[:delay] - left_over[:delay]).abs().max() <= TOLERANCE
    # Over the guided window (weights > 0: the first 5 of the 6 left), the chunk moved towards the left-over.
    assert (guided[:5] - left_over[:5]).norm() < 0.7 * (plain[:5] - left_over[:5]).norm()
    same = policy.predict_action_chunk(frame, noise=noise(policy), inference_delay=delay, prev_chunk_left_over=None)
    assert torch.equal(same[0], plain)


def test_zero_padding_of_the_left_over_is_not_inpainted():
    """LeRobot's RTC engine right-pads the left-over with zero rows to the execution horizon: those
    rows must not pull the chunk towards zero."""
    policy = policy_with_weights()
    policy.config.rtc_config = RTCConfig(execution_horizon=8, prefix_attention_schedule=RTCAttentionSchedule.ONES)
    frame = single_frame(seed=4)
    left_over = policy.predict_action_chunk(single_frame(seed=5), noise=noise(policy, seed=7))[0, 5:]  # 3 left
    padded = torch.cat([left_over, torch.zeros(5, ACTION_DIM)])  # as _normalize_prev_actions_length pads
    unpadded = policy.predict_action_chunk(frame, noise=noise(policy), inference_delay=2, prev_chunk_left_over=left_over)
    assert torch.equal(
        policy.predict_action_chunk(frame, noise=noise(policy), inference_delay=2, prev_chunk_left_over=padded), unpadded
    )
    assert (unpadded[0, :3] - left_over).abs().max() <= TOLERANCE  # ONES: the whole left-over is kept
    assert unpadded[0, 3:].abs().min() > 0  # and nothing after it went to zero


def test_a_left_over_of_the_wrong_shape_fails_naming_it():
    policy = policy_with_weights()
    with pytest.raises(ValueError, match=rf"prev_chunk_left_over has shape \(4, 5\); expected \(L, {ACTION_DIM}\)"):
        policy.predict_action_chunk(single_frame(), inference_delay=1, prev_chunk_left_over=torch.ones(4, 5))


@pytest.mark.slow
def test_lerobot_rollout_runs_fdp_with_rtc_on_the_simulated_fr3(tmp_path):
    """`lerobot-rollout --inference.type=rtc`: LeRobot's RTC engine (a background inference thread,
    its action queue) drives the simulated FR3 with a tiny FDP policy through the guard."""
    import os
    import re
    import subprocess
    import sys
    from pathlib import Path

    from benchmarks.harness.fr3_reach import record

    bin_dir = Path(sys.executable).parent
    env = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}

    def run(args):
        proc = subprocess.run([str(a) for a in args], env=env, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
        return proc.stdout + proc.stderr

    record(tmp_path / "data", episodes=2, steps=12, seed=0)
    run([bin_dir / "lerobot-train", "--dataset.repo_id=local/fr3_two_goal_reach", f"--dataset.root={tmp_path / 'data'}",
         "--policy.type=fdp", "--policy.priority=prop", "--policy.n_obs_steps=1", "--policy.dim_model=32",
         "--policy.n_layers=2", "--policy.n_heads=2", "--policy.device=cpu", "--policy.push_to_hub=false",
         "--steps=4", "--batch_size=4", "--save_freq=4", "--num_workers=0", "--wandb.enable=false",
         f"--output_dir={tmp_path / 'train'}"])
    log = run([bin_dir / "lerobot-rollout", "--strategy.type=base",
               f"--policy.path={tmp_path / 'train' / 'checkpoints' / 'last' / 'pretrained_model'}",
               "--robot.type=fr3", "--robot.backend=sim", "--robot.id=fr3_sim", "--robot.sim_cameras=[]",
               "--robot.safety_threshold=1.0", "--inference.type=rtc", "--inference.rtc.execution_horizon=6",
               "--fps=10", "--duration=3", "--task=reach", "--return_to_initial_position=false", "--play_sounds=false"])
    assert "RTC inference thread started" in log and "Duration limit reached" in log
    accepted, failed = re.search(r"safety guard summary: (\d+) commands accepted, episode_failed=(\w+)", log).groups()
    assert int(accepted) > 5 and failed == "False"
