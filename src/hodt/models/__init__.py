"""Networks: the multi-agent decision transformer (actor)."""
