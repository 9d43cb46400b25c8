"""Reading and writing: tapes, configurations, scenarios, labels, solutions, CCSDS messages."""
