"""The live web HMI: faceplates, trends and controls for the two loops (Starlette + uPlot)."""
