"""Collector-based evaluation, statistics, reports and analyses."""
