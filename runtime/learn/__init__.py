"""Learners that train a policy from a task reward."""
