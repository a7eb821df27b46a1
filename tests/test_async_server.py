"""LeRobot's async inference serving FDP: ``lerobot-fdp-policy-server`` and ``lerobot-fdp-robot-client``.

End to end on loopback (subprocesses): a tiny FDP checkpoint trained by lerobot-train drives the simulated FR3
through LeRobot's server and either client (ours, LeRobot's own); a checkpoint that does not exist is refused
by the server with a message the client prints; the server SIGKILLed (or SIGSTOPped: hung) mid-episode leaves
the arm holding (no command once the client can know), the episode failed and the client gone within its bound. The version
gate and the checks run in-process.
"""

import os
import re
import signal
import time

import pytest

from benchmarks.harness.fr3_async import (
    GUARD,
    SENT,
    client_command,
    parse,
    policy_server,
    start_client,
    train,
    wait_for,
    write_fr3_dataset,
)
from lerobot_fdp.deploy import policy_server as server_cli
from lerobot_fdp.deploy import robot_client as client_cli
from lerobot_fdp.deploy.checks import (
    TESTED_LEROBOT_VERSION,
    check_lerobot_version,
    check_policy_request,
)
from lerobot_fdp.deploy.robot_client import DEFAULT_SERVER_TIMEOUT_S, server_timeout

FPS = 10
SERVED = ["act", "diffusion", "fdp"]
# Where the test is not of the watchdog: a long bound, so that a slow server slows the episode instead of
# ending it (on this 2-core machine at a load average of 8 one inference of the tiny FDP took 2.6 s, past
# the default 2 s: the client rightly counted the server as lost).
PATIENT = "--server_timeout_s=60"
# Where the server is lost on purpose: over twice that inference, so the watchdog does not fire first.
LOST_BOUND_S = 6.0


# --- before any episode: the version gate and the checks (in-process) ---------------------------------------


@pytest.mark.parametrize("cli", [server_cli, client_cli])
def test_another_lerobot_version_is_refused_naming_both(cli, monkeypatch):
    import lerobot

    check_lerobot_version(cli.PROGRAM)  # the installed one passes
    monkeypatch.setattr(lerobot, "__version__", "0.7.0")
    with pytest.raises(SystemExit) as exit_info:
        cli.main()
    message = str(exit_info.value.code)
    assert f"{cli.PROGRAM} was written for LeRobot {TESTED_LEROBOT_VERSION}, but LeRobot 0.7.0 is installed" in message


def test_a_checkpoint_that_does_not_exist_is_named(tmp_path):
    missing = tmp_path / "no_such_run" / "pretrained_model"
    with pytest.raises(ValueError, match=f"checkpoint '{re.escape(str(missing))}' .* does not exist"):
        check_policy_request("fdp", str(missing), SERVED)
    with pytest.raises(ValueError, match="checkpoint 'someone/no-such-fdp' .* does not exist"):  # offline Hub
        check_policy_request("fdp", "someone/no-such-fdp", SERVED)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="has no config.json"):
        check_policy_request("fdp", str(tmp_path / "empty"), SERVED)


def test_a_checkpoint_of_another_policy_type_is_named(tmp_path):
    from lerobot.policies.act.configuration_act import ACTConfig

    ACTConfig(device="cpu").save_pretrained(tmp_path / "act")
    with pytest.raises(ValueError, match="holds a policy of type 'act' .* asked for --policy_type=fdp"):
        check_policy_request("fdp", str(tmp_path / "act"), SERVED)
    with pytest.raises(ValueError, match=r"--policy_type='fdpx' is not served; accepted values: act, diffusion, fdp"):
        check_policy_request("fdpx", str(tmp_path / "act"), SERVED)
    check_policy_request("act", str(tmp_path / "act"), SERVED)  # the type it holds passes


def test_the_watchdog_bound():
    assert server_timeout(None, FPS) == DEFAULT_SERVER_TIMEOUT_S == 2.0
    assert server_timeout(None, 1) == 3.0  # 3 control periods
    assert server_timeout(0.5, 30) == 0.5
    with pytest.raises(ValueError, match=r"--server_timeout_s must be >= 3 control periods \(0.300 s at --fps=10\)"):
        server_timeout(0.2, FPS)


# --- end to end on loopback ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    root = tmp_path_factory.mktemp("async")
    return train(write_fr3_dataset(root / "data"), root / "train", "tiny")


@pytest.fixture
def server(tmp_path):
    with policy_server(tmp_path, FPS) as running:
        yield running


def run_client(command, workdir, name, timeout=120):
    proc, log = start_client(command, workdir, name)
    proc.wait(timeout=timeout)
    return proc.returncode, log.read_text()


def drive_for_a_few_chunks(command, server_log, workdir, name, chunks=4):
    """Run the client until the server has sent ``chunks`` more action chunks and a second more, then SIGINT."""
    chunks_before = server_log.read_text().count("Action chunk #")
    proc, log_path = start_client(command, workdir, name)
    assert wait_for(lambda: server_log.read_text().count("Action chunk #") >= chunks_before + chunks
                    or proc.poll() is not None, 120)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=60)
    return proc.returncode, log_path.read_text()


@pytest.mark.slow
def test_fdp_served_drives_the_sim_fr3_and_a_missing_checkpoint_is_refused(checkpoint, server, tmp_path):
    _, port, server_log = server

    # A checkpoint that does not exist: refused on the server, named on both sides (the message for one of
    # another type comes from the same check: test_a_checkpoint_of_another_policy_type_is_named).
    missing = tmp_path / "no_such_run"
    rc, log = run_client(client_command(missing, port, FPS), tmp_path, "missing")
    assert rc == 2, log[-3000:]
    assert f"checkpoint '{missing}' (--pretrained_name_or_path) does not exist" in log
    assert "INVALID_ARGUMENT" in log and "0 commands accepted" in log  # the robot was disconnected, never commanded
    assert "Refusing the policy" in server_log.read_text()

    # The trained FDP, through lerobot-fdp-robot-client and then LeRobot's own robot_client: the client's loop
    # on the sim FR3 for a bounded time (a few chunks), then Ctrl-C.
    for name, module, extra in [("ours", "lerobot_fdp.deploy.robot_client", [PATIENT]),
                                ("lerobot", "lerobot.async_inference.robot_client", [])]:
        rc, log = drive_for_a_few_chunks(client_command(checkpoint, port, FPS, *extra, module=module), server_log,
                                         tmp_path, name)
        guard = GUARD.search(log)
        assert guard, log[-3000:]
        # Counted on the robot: every command the client sent passed the FR3's 0.1 rad joint-delta guard. The
        # counts agree although the SIGINT falls anywhere: a command under way is checked, sent and counted
        # whole first (FR3.send_action and the client's control_loop_action defer it).
        accepted = int(guard.group(1))
        assert accepted == int(SENT.search(log).group(1)) >= 16, log[-3000:]
        assert guard.group(2) == "False" and "SAFETY STOP" not in log
        if name == "ours":
            assert rc == 0, log[-3000:]
            result = parse(log)
            assert result["executed"] == accepted and result["fault_at"] is None
    served = server_log.read_text()
    # LeRobot's server ran the policy's predict_action_chunk: n_action_steps=8 actions of the FR3's 8 scalars.
    assert "action shape: torch.Size([1, 8, 8])" in served and "Policy type: fdp" in served


@pytest.mark.slow
@pytest.mark.parametrize("fault", ["killed", "hung"])
def test_server_lost_mid_episode_holds_the_arm_fails_the_episode_and_ends_the_client(fault, checkpoint, server,
                                                                                     tmp_path):
    """killed: SIGKILL, the calls in flight fail at once; hung: SIGSTOP, the server stays connected and never
    answers, so only the watchdog's bound (``LOST_BOUND_S``) ends the episode."""
    proc_server, port, server_log = server
    command = client_command(checkpoint, port, FPS, f"--server_timeout_s={LOST_BOUND_S:g}")
    proc, log_path = start_client(command, tmp_path, fault)
    assert wait_for(lambda: server_log.read_text().count("Action chunk #") >= 3 or proc.poll() is not None, 120)
    signalled_at = time.time()
    os.kill(proc_server.pid, signal.SIGKILL if fault == "killed" else signal.SIGSTOP)
    if fault == "killed":
        proc_server.wait(timeout=30)
    gone_at = time.time()  # from here nothing answers on the port
    rc = proc.wait(timeout=30)
    ended_after = time.time() - signalled_at
    if fault == "hung":
        os.kill(proc_server.pid, signal.SIGCONT)
    log = log_path.read_text()
    result = parse(log)
    assert rc == 1, log[-3000:]
    assert "POLICY SERVER LOST: " in log and f"policy server at 127.0.0.1:{port}" in log
    assert result["episode_failed"] and "episode_failed=True (policy server lost:" in log
    assert result["executed"] == result["accepted"] == result["sent"] > 0  # the arm was moving when it happened
    lost_after = result["fault_at"] - signalled_at
    if fault == "killed":  # seen at once
        assert "UNAVAILABLE" in log and lost_after < 1.0, lost_after
    else:  # seen at the watchdog's bound: the observation's deadline, or no chunk while nothing is queued
        assert "DEADLINE_EXCEEDED" in log or "no action chunk from the policy server" in log
        assert LOST_BOUND_S - 0.5 < lost_after < LOST_BOUND_S + 2.0, lost_after
    # Nothing was sent once the client could know. Killed: a command can only have been in flight (within one
    # control period) while the server died. Hung: until the bound the client cannot tell a hung server from
    # a slow one, so it may still execute the rest of the chunk it holds (8 actions), never more.
    assert result["last_command_at"] <= result["fault_at"]
    assert result["last_command_at"] < gone_at + (1 if fault == "killed" else 8) / FPS
    # Bounded end: the client exits right after the robot is disconnected (Python's slow teardown skipped), as
    # timed by its own clock; this test's clock also counts the time a loaded machine leaves this process
    # waiting to be scheduled (once 6 s of it under two parallel pytest runs), so it only bounds it loosely.
    assert result["exits_at"] is not None and result["exits_at"] - result["fault_at"] < 4.0, result
    assert ended_after < lost_after + 15.0, ended_after
