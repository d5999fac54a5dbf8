"""The scenario files (TOML), shipped inside the package as relloc.scenarios."""
