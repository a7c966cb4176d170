"""The library's error for bad input, and the family built on it.

Every input a user hands World Pilot (a command-line flag, a dataset file, the prior cache, a checkpoint, a WAM
directory, a server message) is checked where it enters, and a bad one raises a `UserError` whose message names the
field, what was expected, what was found and, where there is one, the fix. The library never exits the process:
`worldpilot` (cli.py) catches the family by type, prints the message on one line and exits 2
(`WORLDPILOT_TRACEBACK=1` shows where it was raised). The subclasses say which boundary, and keep a builtin base
where callers have relied on one (`CheckpointError` is also a RuntimeError, `KeyMapError` a ValueError, ...):

    DatasetError, KeyMapError, NormalizationError   data/         a LeRobot dataset, its key map, its statistics
    CheckpointError                                 checkpoint.py a policy checkpoint
    PriorCacheError                                 wam/cache.py  the prior cache
    WamCheckpointError                              wam/common.py a WAM directory
    ObservationError                                runtime/      an observation handed to a policy
    CollectError, GroundingError                    sim/          the experts' datasets, the grounding set

Errors that are not the user's (a bug, a failed collective) stay ordinary exceptions with their stack trace.
"""


class UserError(Exception):
    """A bad input: the message names the field, what was expected and what was found."""
