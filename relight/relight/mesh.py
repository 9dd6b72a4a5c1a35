"""relight's name for the shared mesh and sharding rules: this module *is* eval.sharding.

Both trainers take their mesh axes and sharding rules from one module
(eval/eval/sharding.py, see its doc). The alias is the module object itself, not
a copy of its names, so a knob set through either name (MIN_FSDP_SIZE) is the
one the rules read.
"""
import sys

from eval import sharding as _shared

sys.modules[__name__] = _shared
