"""What code that walks or caches traces shares: the sub-jaxprs of call-like primitives
and a bounded cache keyed by the systems and controllers in use."""

import collections

#: Sub-jaxpr parameters of call-like primitives (walkers of a jaxpr follow them inline).
CALL_JAXPR_PARAM = {
    "pjit": "jaxpr",
    "jit": "jaxpr",
    "closed_call": "call_jaxpr",
    "core_call": "call_jaxpr",
    "checkpoint": "jaxpr",
    "remat": "jaxpr",
    "custom_jvp_call": "call_jaxpr",
    "custom_vjp_call": "call_jaxpr",
    "custom_vjp_call_jaxpr": "fun_jaxpr",
}


class BoundedCache(collections.OrderedDict):
    """A dict that forgets its oldest entry beyond `size` entries (caches keyed by the
    systems and controllers in use, which a long session may create many of)."""

    def __init__(self, size: int):
        super().__init__()
        self.size = size

    def __setitem__(self, key, value):
        super().__setitem__(key, value)
        if len(self) > self.size:
            self.popitem(last=False)
