"""Entry points turn user mistakes and Ctrl-C into one line on stderr, with exit status 2 (130)."""

import pytest

from ulfloc_ns.common.errors import UserError, reported


@pytest.mark.parametrize("exc, code, text", [(UserError("a.txt:3: expected 'name MODEL W H'"), 2,
                                               "prog: error: a.txt:3: expected 'name MODEL W H'"),
                                              (KeyboardInterrupt(), 130, "prog: interrupted")])
def test_reported_ends_with_one_line(exc, code, text, capsys):
    with pytest.raises(SystemExit) as e:
        with reported("prog"):
            raise exc
    err = capsys.readouterr().err
    assert e.value.code == code and err.startswith(text) and len(err.strip().splitlines()) == 1


def test_other_exceptions_are_not_hidden():
    with pytest.raises(ZeroDivisionError):
        with reported("prog"):
            1 / 0
