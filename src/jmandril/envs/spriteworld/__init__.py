"""SpriteWorld (appendix A.2): procedural terrain, sprites, tasks and data sets.

Modules: `sprites` (the unit library), `terrain` (tiles and the seamless traversal),
`task` (placing units, true cost, rendering, the shared grid MDP), `dataset`
(generation, the versioned on-disk format, loading), `show` (pictures), and `methods`
(the four methods, meta-test adaptation and EVD: the family that training and
evaluation drive).
"""

from jmandril.envs.spriteworld.dataset import (
    FORMAT,
    SPLITS,
    VERSION,
    DataError,
    Split,
    expert_log_policy,
    generate,
    load_split,
    read_manifest,
)
from jmandril.envs.spriteworld.sprites import HELD_OUT, SpriteLibrary, build_library
from jmandril.envs.spriteworld.task import (
    EVAL_MARGIN,
    HORIZON,
    Environment,
    sample_environment,
    spriteworld_mdp,
)

__all__ = [
    "FORMAT", "SPLITS", "VERSION", "DataError", "Split", "expert_log_policy", "generate",
    "load_split", "read_manifest", "HELD_OUT", "SpriteLibrary", "build_library",
    "EVAL_MARGIN", "HORIZON", "Environment", "sample_environment", "spriteworld_mdp",
]
