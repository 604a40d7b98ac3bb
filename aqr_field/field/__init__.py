"""The field's geometry: grid and fence, camera projection, the AQR score, plan export."""
