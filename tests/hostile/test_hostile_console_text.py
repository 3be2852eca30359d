"""Messages that quote data (file names, class names) reach stderr as text: square brackets in
them are not console markup."""

from __future__ import annotations

import pytest

from geograph_cli.cli import console


@pytest.mark.parametrize("say", [console.info, console.warn])
def test_bracketed_names_in_messages_print_as_written(say, capsys) -> None:
    console.set_verbosity(console.NORMAL)
    say("skipped [/x].jpg and [bold]b[/bold].jpg")
    err = capsys.readouterr().err
    assert "[/x].jpg" in err and "[bold]b[/bold].jpg" in err
