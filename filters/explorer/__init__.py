"""Explorer XI's sun and earth sensors (Moore 1960): observations, direct and batch solutions, filter."""
