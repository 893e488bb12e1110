"""The Python API behind ``cmda/__init__.py`` (an app-edge layer beside ``cmda.commands``).

``experiment``: :class:`Experiment` and :func:`load`; ``result``: :class:`Result`,
:class:`Comparison`, typed metrics and :func:`open_run`; ``run``: :func:`run`, :func:`check`,
:func:`sweep`. Import them from ``cmda``.
"""
