"""The `adageovln` command: its subcommands live by area in `adageovln.cli`, and bad input of any
of them reaches the one handler of `main` (one line on stderr, status 2)."""

from __future__ import annotations

import json

import pytest

from adageovln.cli import COMMANDS, build_parser, main


def test_every_command_is_listed_once():
    names = [name for name, *_ in COMMANDS]
    assert len(names) == len(set(names))
    text = build_parser().format_help()
    assert all(name in text for name in names)


@pytest.mark.parametrize(("argv", "names"), [
    (["merge", "{tmp}/absent"], "absent is not an evaluation run folder"),
    (["report", "{tmp}/absent"], "no such run folder"),
    (["compare", "{tmp}/a.jsonl", "{tmp}/b.jsonl"], "does not exist"),
    (["world-rollouts", "--baseline", "forward", "--episodes", "{tmp}/absent"], "absent"),
])
def test_bad_input_of_a_command_is_one_line_and_status_2(argv, names, tmp_path, capsys):
    argv = [a.format(tmp=tmp_path) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"adageovln {argv[0]}: error: ") and err.count("\n") == 1 and names in err, err


def test_debug_raises_the_input_error_itself(tmp_path):
    from adageovln.errors import RunNotFound

    with pytest.raises(RunNotFound):
        main(["--debug", "merge", str(tmp_path / "absent")])


def test_serve_replay_runs_world_episodes_through_a_server_it_starts(tiny_checkpoint, tiny_world, tmp_path, capsys):
    pytest.importorskip("websockets")
    out = tmp_path / "replay.json"
    assert main(["serve-replay", "--checkpoint", str(tiny_checkpoint), "--world", str(tiny_world), "--limit", "1",
                 "--max-steps", "3", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["episodes"] == 1 and result["all_actions_equal"]
    assert "every action equal: True" in capsys.readouterr().out


def test_sigterm_stops_a_command_as_ctrl_c_does_and_its_finally_blocks_run(monkeypatch, capsys):
    import os
    import signal
    import time

    from adageovln import cli

    flushed = []

    def killed_while_writing(args):
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(30)  # the handler interrupts this
            return 0
        finally:
            flushed.append(True)  # where a writer flushes what the command finished

    commands = [(name, text, add, killed_while_writing if name == "info" else run) for name, text, add, run in COMMANDS]
    monkeypatch.setattr(cli, "COMMANDS", commands)
    before = signal.getsignal(signal.SIGTERM)
    started = time.monotonic()
    assert main(["info"]) == 130
    assert flushed == [True] and time.monotonic() - started < 10
    assert capsys.readouterr().err == "adageovln info: interrupted; what it had finished is kept\n"
    assert signal.getsignal(signal.SIGTERM) is before  # the caller's handler is back
