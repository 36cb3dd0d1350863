"""Policies: active probing at test time, then acting with the probe clips in context."""
