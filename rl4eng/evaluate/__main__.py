"""``python -m rl4eng.evaluate``: see :mod:`rl4eng.evaluate.cli`."""

from rl4eng._startup import exit_quietly_on_interrupt

# Before the 3 s of imports: Ctrl-C exits in one line.
exit_quietly_on_interrupt()

from rl4eng.evaluate.cli import main  # noqa: E402

main()
