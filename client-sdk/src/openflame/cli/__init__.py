"""The ``openflame`` command: one tool, with a sub-command group per installed part."""
