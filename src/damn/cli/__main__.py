"""``python -m damn.cli`` is the ``damn`` command, as ``python -m damn`` is."""

from damn.cli import main

main()
