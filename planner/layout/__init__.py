"""`planner layout`: each part's build orientation and place on the plate for the least build time at T_ref."""
