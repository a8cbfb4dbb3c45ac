"""The default configs: installed as the package app.default_configs (pyproject's package-dir), read by app.configs."""
