"""Figures and Markdown summaries of solutions; what a simulated tape shows."""
