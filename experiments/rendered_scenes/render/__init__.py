"""The renderer of the rendered-scenes study (its own environment: render.sh)."""
