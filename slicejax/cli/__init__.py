"""The command line, the outermost layer: every argparse parser of slicejax lives here.

``slicejax COMMAND`` (:mod:`.main`, also ``python -m slicejax``) with the commands of
:mod:`.acquire` (plan, acquire, device-emulator), :mod:`.baseline`, :mod:`.render` and
:mod:`.fit`; ``python -m slicejax.study COMMAND`` is :mod:`.study`. Library code imports
nothing from here.
"""

from slicejax.cli.main import (
    OneLineParser,
    UserError,
    _setup_jax,  # noqa: F401  (the study CLI, the benchmark and tests use it)
    _user_errors,  # noqa: F401
    add_transform_options,
    build_parser,
    error_line,
    main,
    run,
    source,
)

__all__ = ["OneLineParser", "UserError", "add_transform_options", "build_parser", "error_line", "main", "run",
           "source"]
