"""Lost-in-space identification (SCAT, seed 001 Chapter 3 II): raw pulses to labelled transits."""
