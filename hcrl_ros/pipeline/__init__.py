"""`hcrl reproduce`: the declared pipeline from nothing to every shipped model and table (docs/design.md §7)."""
