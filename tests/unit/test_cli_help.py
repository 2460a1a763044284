"""`--help` lists the allowed values of every option with a fixed set of them (click.Choice)."""

from __future__ import annotations

import re

import click
import pytest
from click.testing import CliRunner

from bidirpen_ray.cli import main
from bidirpen_ray.config import ALGORITHM_NAMES, VARIANTS


def _help(*command: str) -> str:
    result = CliRunner().invoke(main, [*command, "--help"], terminal_width=100)
    assert result.exit_code == 0, result.output
    return result.output


def _commands(group: click.Group, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    found: list[tuple[str, ...]] = []
    for name, command in group.commands.items():
        path = (*prefix, name)
        if isinstance(command, click.Group):
            found += _commands(command, path)
        else:
            found.append(path)
    return found


def _choices_in_help(text: str, option: str) -> list[str]:
    """The ``[a|b|c]`` metavar click prints after ``option`` in a help text."""
    match = re.search(rf"{re.escape(option)}\s+\[([^\]]+)\]", text)
    assert match is not None, f"{option} shows no choices in:\n{text}"
    return match.group(1).split("|")


def test_train_lists_the_schema_algorithms_and_variants() -> None:
    text = _help("train")
    assert _choices_in_help(text, "--algo") == list(ALGORITHM_NAMES)
    assert _choices_in_help(text, "--variant") == list(VARIANTS)


def test_train_env_says_any_maniskill_id_works() -> None:
    text = " ".join(_help("train").split())  # help lines wrap
    assert "any ManiSkill3 task id" in text


@pytest.mark.parametrize("command", _commands(main), ids=" ".join)
def test_every_choice_option_lists_its_choices(command: tuple[str, ...]) -> None:
    options = [
        p
        for p in _param_owner(command).params
        if isinstance(p, click.Option) and isinstance(p.type, click.Choice) and not p.hidden
    ]
    text = _help(*command)
    for option in options:
        assert _choices_in_help(text, option.opts[-1]) == list(option.type.choices)  # type: ignore[attr-defined]


def test_choice_options_exist_beyond_train() -> None:
    """The parametrized check above has something to check outside `train` too."""
    with_choices = {
        command
        for command in _commands(main)
        if any(
            isinstance(p, click.Option) and isinstance(p.type, click.Choice)
            for p in _param_owner(command).params
        )
    }
    assert {("train",), ("cluster", "sbatch")} <= with_choices


def _param_owner(command: tuple[str, ...]) -> click.Command:
    owner: click.Command = main
    for name in command:
        assert isinstance(owner, click.Group)
        owner = owner.commands[name]
    return owner
