"""The README's command table says what `--help` says: every command, every option, and which are optional.

Each synopsis in the table's first column is compared with one rendered from the argparse parser that
`pfd` runs, so an option added to the parser and not to the README (or marked required in the README
when it has a default) fails here, with the line the README should have.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from pfd.cli import build_parser

README = Path(__file__).resolve().parents[1] / "README.md"


def _leaves(parser: argparse.ArgumentParser, words: tuple[str, ...] = ()) -> dict[tuple[str, ...], argparse.ArgumentParser]:
    """Every runnable command as its words (("diag", "s300"), ...) and its parser."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        return {words: parser}
    found: dict[tuple[str, ...], argparse.ArgumentParser] = {}
    for name, child in subs[0].choices.items():
        found.update(_leaves(child, (*words, name)))
    return found


def _metavar(action: argparse.Action) -> str:
    if action.metavar is not None:
        return str(action.metavar)
    if action.choices is not None:
        return "|".join(str(c) for c in action.choices)
    return action.dest.upper()


def synopsis(words: tuple[str, ...], parser: argparse.ArgumentParser) -> str:
    """``pfd WORDS POSITIONALS [--option VALUE] ...`` in the parser's order, optional parts in brackets."""
    parts = ["pfd", *words]
    for action in parser._get_positional_actions():
        name = _metavar(action)
        parts.append({"?": f"[{name}]", "+": f"{name}..."}.get(str(action.nargs), name))
    for action in parser._get_optional_actions():
        if isinstance(action, argparse._HelpAction):
            continue
        option = next(o for o in action.option_strings if o.startswith("--"))
        text = option if action.nargs == 0 else f"{option} {_metavar(action)}"
        parts.append(text if action.required else f"[{text}]")
    return " ".join(parts)


def _readme_synopses() -> dict[tuple[str, ...], str]:
    """The table's synopses, keyed by their command words (code spans starting with `pfd ` in column one)."""
    text = README.read_text()
    table = text[text.index("## Commands") :]
    table = table[: table.index("\n\n", table.index("| Command"))]
    found: dict[tuple[str, ...], str] = {}
    for row in table.splitlines()[2:]:
        first = re.split(r"(?<!\\)\|", row)[1]
        for span in re.findall(r"`(pfd [^`]*)`", first):
            span = span.replace("\\|", "|")
            words = tuple(w for w in span.split()[1:3] if re.fullmatch(r"[a-z0-9]+", w))
            assert words not in found, f"{' '.join(words)} is in the README's table twice"
            found[words] = span
    return found


LEAVES = _leaves(build_parser())


def test_every_command_is_in_the_readme_and_nothing_else_is() -> None:
    documented = {w[: len(k)] for w in _readme_synopses() for k in LEAVES if w[: len(k)] == k}
    assert documented == set(LEAVES)


@pytest.mark.parametrize("words", sorted(LEAVES), ids=[" ".join(w) for w in sorted(LEAVES)])
def test_the_readme_synopsis_is_what_the_parser_takes(words: tuple[str, ...]) -> None:
    readme = {w[: len(words)]: s for w, s in _readme_synopses().items() if w[: len(words)] == words}
    assert readme.get(words) == synopsis(words, LEAVES[words]), "README.md should say: " + synopsis(words, LEAVES[words]).replace("|", "\\|")
