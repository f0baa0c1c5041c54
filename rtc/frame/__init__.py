"""The per-frame math of the loop: WFS photometry (wfs) and the DM channel sum and stroke clip (dm)."""
