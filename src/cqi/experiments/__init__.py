"""The paper's experimental protocol: configurations, sweeps over them, results, the report."""
