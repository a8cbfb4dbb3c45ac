"""Quality and cost: report and its figures, stress suite, sweep, bench, re-estimation of recorded sessions."""
