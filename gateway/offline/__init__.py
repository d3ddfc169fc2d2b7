"""Fast offline path: the gateway over a whole recorded log at once (numpy), same outputs as streaming."""
