"""What a newcomer's typos get from the command line: an unknown or abbreviated flag is refused
with the subcommand's own usage (exit 2), and a busy port names the setting to change."""

from __future__ import annotations

import argparse
import socket

import pytest

from app.cli import build_parser, main
from app.server import serve


def _subcommands() -> list[str]:
    actions = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    return sorted(actions[0].choices)


@pytest.mark.parametrize("command", _subcommands())
def test_an_unknown_flag_prints_the_subcommands_usage(
    command: str, capsys: pytest.CaptureFixture[str]
) -> None:
    # The subcommand's required flags given (any text), so that the unknown one is what is told.
    sub = next(
        a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)
    ).choices[command]
    required = [a.option_strings[0] for a in sub._actions if a.required and a.option_strings]
    with pytest.raises(SystemExit) as exc:
        main([command, *(x for flag in required for x in (flag, "x")), "--no-such-flag", "1"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(f"usage: expertpid {command} ")
    assert f"expertpid {command}: error: unrecognized arguments: --no-such-flag 1" in err


def test_an_abbreviated_flag_is_not_taken_for_the_whole_one(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["run", "--scenari", "circle", "--duration", "0.1"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "usage: expertpid run " in err and "unrecognized arguments: --scenari circle" in err
    for parser in [build_parser(), *[
        a.choices[c] for a in build_parser()._actions
        if isinstance(a, argparse._SubParsersAction) for c in a.choices
    ]]:  # fmt: skip
        assert parser.allow_abbrev is False, parser.prog


def test_a_busy_port_names_the_setting_to_change(
    tmp_path, capsys: pytest.CaptureFixture[str]
) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert serve(port=port, db_url=f"sqlite:///{tmp_path / 'ok.db'}") == 2
    err = capsys.readouterr().err
    assert f"cannot listen on 127.0.0.1:{port}" in err
    assert "EXPERTPID_PORT" in err and "--port" in err
