"""Mission lifecycle: pure state machine, mission description and plans, async driver."""
