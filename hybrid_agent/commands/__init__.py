"""The library's command-line commands, one module each (``hybrid-agent NAME``; the table is
``hybrid_agent.cli.COMMANDS``). Each module has ``HELP``, ``add_arguments(parser)`` and
``run(args) -> exit code``, and imports what it runs only inside ``run``, so that building the
parser stays light. They are the entry floor: nothing of the library imports them.
"""
