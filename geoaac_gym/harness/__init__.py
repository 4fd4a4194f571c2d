"""The evaluation harness: rollouts, sweeps, run directories, statistics, reports, the study.

Built on the core (:mod:`geoaac_gym`), the envs (:mod:`geoaac_gym.envs`) and the policies
(:mod:`geoaac_gym.policies`); the command line (:mod:`geoaac_gym.cli`) is built on it.
"""
