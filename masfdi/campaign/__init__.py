"""Campaigns: many runs over seeds, amplitudes and agents on an executor, with statistics, resume and figures."""
