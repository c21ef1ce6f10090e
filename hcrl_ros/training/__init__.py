"""Training and evaluation: `evaluation` (batched evaluation of agents, `hcrl eval`) and `paper_results`
(the paper's tables as data). Import the submodules directly; this package imports nothing heavy."""
