"""Flow-matching policies for geoaac-gym (installed as ``geoaac_gym.policies``).

The policy protocol, the reference flow policy and its checkpoints arrive with the policies issue.
"""
