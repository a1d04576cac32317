"""The comparison grid: specs (TOML), the job plan, the lane runner, the statistics and the report."""
