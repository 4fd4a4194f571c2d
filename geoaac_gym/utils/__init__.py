"""Shared infrastructure of geoaac-gym: one home for each helper the layers above use.

* :mod:`~geoaac_gym.utils.validation` — argument checks that name the argument and the value;
* :mod:`~geoaac_gym.utils.io_utils` — atomic, durable writes (temporary file, fsync, rename);
* :mod:`~geoaac_gym.utils.provenance` — package versions and the git commit, for run records;
* :mod:`~geoaac_gym.utils.progress` — the progress bar of long jobs (tqdm, or nothing);
* :mod:`~geoaac_gym.utils.resume` — the resume rule of the long-running commands;
* :mod:`~geoaac_gym.utils.observations` — batches of (dict) observations, one row per env;
* :mod:`~geoaac_gym.utils.mujoco_gl` — the default MuJoCo rendering backend.

Part of the core layer: NumPy and the standard library only.
"""
