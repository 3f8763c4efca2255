"""MuJoCo digital twin of the MIT Mini Cheetah: the model, its actuation and its sensors.

Modules, in the order data flows: :mod:`robot` (constants and conventions),
:mod:`embodiment` (the body shape type), :mod:`kinematics` (the robot's leg formulas),
:mod:`model` (MjSpec builder), :mod:`actuation` (the joint law), :mod:`policy_io`
(observation and action maps), :mod:`twin` (one simulated robot), :mod:`server` (the LCM
server), :mod:`log_replay` (the twin driven by a log's commands), :mod:`env` (the batched training
environment).
"""
