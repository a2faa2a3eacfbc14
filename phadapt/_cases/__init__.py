"""Named cases: a system with its default desired motion and gains, by name.

Private subpackage (above `_controllers`, `_robots` and `_batch`, which it combines);
the names below are its interface.
"""

from ._registry import (
    SYSTEMS as SYSTEMS,
    Case as Case,
    PayloadSampler as PayloadSampler,
    case as case,
    parse_uncertain as parse_uncertain,
)
