"""What the CLI tests share."""

from __future__ import annotations

import pytest


def one_line_error(capsys: pytest.CaptureFixture[str], *needles: str) -> str:
    err = capsys.readouterr().err
    assert err.startswith("prowam: error: ") and err.count("\n") == 1, err
    for needle in needles:
        assert needle in err, err
    return err
