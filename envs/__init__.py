"""Environment integrations for geoaac-gym (installed as ``geoaac_gym.envs``).

The task registry, suites, perturbations and experts arrive with the environments issue.
"""
