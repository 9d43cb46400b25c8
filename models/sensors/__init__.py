"""Transit sensors: the star scanner's slits, Explorer XI's sun and earth sensors."""
