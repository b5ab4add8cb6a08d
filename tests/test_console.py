"""`train.console.Console`: what a command says, once where asked, and its progress bars."""

import io

from train.console import Console


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_notes_and_warnings_asked_once_are_said_once_per_console():
    stream = io.StringIO()
    console = Console(stream)
    for _ in range(3):
        console.note("no --vgg weights", once=True)
        console.warn("random DinoV2", once=True)
    console.error("bad")
    Console(stream).note("no --vgg weights", once=True)  # another console: said again
    assert stream.getvalue().splitlines() == [
        "note: no --vgg weights",
        "warning: random DinoV2",
        "error: bad",
        "note: no --vgg weights",
    ]


def test_a_bar_into_a_log_is_whole_lines_never_carriage_returns():
    stream = io.StringIO()
    console = Console(stream)
    with console.progress(10, "hafmat synth", "sample", every=5) as bar:
        for _ in range(10):
            bar.update(1, loss="0.5")
    assert "\r" not in stream.getvalue()
    assert stream.getvalue().splitlines() == [
        "hafmat synth: 5/10 samples  loss 0.5",
        "hafmat synth: 10/10 samples  loss 0.5",
    ]


def test_on_a_terminal_a_line_goes_above_the_live_bar():
    stream = _Terminal()
    console = Console(stream)
    with console.progress(4, "train", "step") as bar:
        bar.update(2)
        console.say("stopped by SIGINT: saved step 2")
        bar.update(2)
    text = stream.getvalue()
    # tqdm clears the bar's line, writes the message on a line of its own, redraws the bar.
    assert "\rstopped by SIGINT: saved step 2\n" in text


def test_a_muted_console_and_a_disabled_bar_say_nothing():
    stream = _Terminal()
    Console(stream, muted=True).warn("not on this process")
    with Console(stream).progress(3, "eval test", "sample", enabled=False) as bar:
        bar.update(3)
    assert stream.getvalue() == ""


def test_timed_names_the_stage_and_its_time():
    stream = io.StringIO()
    with Console(stream).timed("training", "demo"):
        pass
    first, second = stream.getvalue().splitlines()
    assert first == "[demo] training ..."
    assert second.startswith("[demo] training: done in ") and second.endswith(" s")
