"""The command-line programs: ``scripts/<name>.py`` and the ``ddpg-jax-<name>`` commands run these.

The checks they share (:func:`~ddpg_jax.utils.folder_problem`, :func:`~ddpg_jax.utils.read_json_object`,
:func:`~ddpg_jax.utils.one_line`) live in :mod:`ddpg_jax.utils`, where the library uses them too.
"""
