"""Experiment protocols: schema, runner and the shipped library."""
