"""Shared check for the CLI's bad-input contract: one `error:` line, non-zero exit, no traceback."""


def single_error(result, *needles) -> str:
    assert result.exit_code != 0
    assert isinstance(result.exception, SystemExit), result.exception  # not an uncaught traceback
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for needle in needles:
        assert needle in lines[0]
    return lines[0]
