"""Alarms: rules per tube, alarms raised and cleared by comparisons, and their webhooks."""
