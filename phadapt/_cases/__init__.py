"""Named cases: a system with its default desired motion and gains, by name.

Private subpackage (above `_controllers` and `_robots`, which it combines);
the names below are its interface.
"""

from ._registry import (
    SYSTEMS as SYSTEMS,
    Case as Case,
    case as case,
)
