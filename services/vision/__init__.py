"""Tool-head service: tip camera with fiducial localisation, suction cup with vacuum sensing, tip force."""
