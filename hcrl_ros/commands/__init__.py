"""The commands and reports built on the trainers and evaluation: `hcrl train-*`, the tables and figures,
rendering, `hcrl bench train`. Import the submodules directly; this package imports nothing heavy."""
