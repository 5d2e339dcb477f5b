"""The soft arm as reinforcement-learning environments: ``envs.load("tip")`` -> a dm_control Environment.

The Gymnasium adapter (``stiffflop_mj.envs.gym_adapter``, extra ``rl``) registers ``stiffflop_mj/SoftArm-v0``.
"""

from stiffflop_mj.envs.soft_arm import ACTIONS, POINTS, ArmPhysics, EnvOptions, SoftArmTask, load

__all__ = ["ACTIONS", "POINTS", "ArmPhysics", "EnvOptions", "SoftArmTask", "load"]
