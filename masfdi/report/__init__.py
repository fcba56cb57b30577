"""The report of a run or a campaign: report.html, the console summaries and the figures."""
