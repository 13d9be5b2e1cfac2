"""Policies: modality experts with K sub-policies, the router, and the composed (consensus) policy."""
