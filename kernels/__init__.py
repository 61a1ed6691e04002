"""Warp kernels and functions of warpcage (``@wp.kernel``, ``@wp.func``, ``@wp.struct`` only, no orchestration).

One module per math topic; the orchestration that launches them lives in the ``warpcage`` package.
"""
