"""Scenarios: the YAML schema, its resolution into a frozen :class:`Experiment`, and loading.

Import what you need from the submodules: ``load`` (``load_experiment``), ``experiment``
(the resolved types, numpy only), ``errors`` (``ScenarioError``). ``schema`` and ``resolve``
are private to this package (an import-linter contract keeps them so).
"""
