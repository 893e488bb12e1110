"""A plug-in module that fails while it is imported (not with ImportError). Used by test_scenario."""

raise RuntimeError("plugin_broken: this module cannot be initialised")
