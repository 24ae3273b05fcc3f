"""The kprlang runtime: environments, policies, learners, fusion and attacks."""
