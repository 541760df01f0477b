"""The experiment configs (TOML), shipped in the wheel as the package `sweeps.configs`."""
