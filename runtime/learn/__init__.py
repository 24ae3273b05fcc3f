"""Learners that train a policy from a task reward: `dqn` and `ppo` (each readable top to bottom, its
hyper-parameters in one dataclass), `bc` (behaviour cloning with DAgger rounds, refined by DQN),
`distill` (a rule or recycled policy into a network), `adversarial` (the attacks that perturb training
states) and `common` (the argument types they share and the resume file that makes a killed run end
exactly as an uninterrupted one)."""
