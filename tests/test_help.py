"""Every option of ns-localize and of our dataparsers has a help line (tyro takes it from the field's
docstring), and every parser has a description."""

import dataclasses
import typing

import pytest
from tyro import _docstrings

from ulfloc_ns.dataparsers import specs
from ulfloc_ns.scripts.localize import COMMANDS

PARSERS = [specs.posed_colmap, specs.sevenscenes, specs.twelvescenes, specs.cambridge]


def undocumented(cls, prefix: str = ""):
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        if f.name.startswith("_"):
            continue
        if dataclasses.is_dataclass(hints[f.name]):
            out += undocumented(hints[f.name], f"{prefix}{f.name}.")
        elif not _docstrings.get_field_docstring(cls, f.name, ()):
            out.append(prefix + f.name)
    return out


@pytest.mark.parametrize("cls", list(COMMANDS.values()) + [type(p.config) for p in PARSERS], ids=lambda c: c.__name__)
def test_every_option_has_help(cls):
    assert cls.__doc__ and not undocumented(cls), undocumented(cls)


def test_every_parser_has_a_description():
    assert all(p.description for p in PARSERS)
