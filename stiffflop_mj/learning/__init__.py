"""Learning layer: GMM/GMR by weighted EM (paper Eqs. 1-2), the GMM policy, reward-weighted EM (Eq. 3), CMA-ES.

Arrays in, arrays out: nothing here knows about robots."""

from stiffflop_mj.learning.checks import (
    as_cov,
    as_rng,
    spd,
)
from stiffflop_mj.learning.cmaes import (
    CMAES,
    CMAUnavailable,
)
from stiffflop_mj.learning.gmm import (
    GMM,
    NotFittedError,
    select_n_components,
)
from stiffflop_mj.learning.policy import (
    GMMPolicy,
)
from stiffflop_mj.learning.rwem import (
    FLOOR_RULES,
    RewardWeightedEM,
    rng_from_json,
    rng_state_to_json,
)

__all__ = [
    "CMAES",
    "CMAUnavailable",
    "FLOOR_RULES",
    "GMM",
    "GMMPolicy",
    "NotFittedError",
    "RewardWeightedEM",
    "as_cov",
    "as_rng",
    "rng_from_json",
    "rng_state_to_json",
    "select_n_components",
    "spd",
]
