"""The command-line programs: ``scripts/<name>.py`` and the ``ddpg-jax-<name>`` commands run these.

The checks they share (:func:`~ddpg_jax.core.utils.folder_problem`, :func:`~ddpg_jax.core.utils.read_json_object`,
:func:`~ddpg_jax.core.utils.one_line`) live in :mod:`ddpg_jax.core.utils`, where the library uses them too.
"""
