"""Policies as the study holds them: the networks and the one checkpoint format (`checkpoint`), the
formats of other libraries read into it (`foreign`: SB3 zips, CleanRL layouts, bare state dicts, a
user's module), and a task's policy source bound to a frozen network (`bind`: a checkpoint, a rule, a
module; or the policy stage 1 trained)."""
