"""Looking at runs: representation health, statistics, reports and figures."""
