"""The observer design: L0 from the H2 Riccati equation, ΔL from the H2/H- LMIs, their certificates, the isolation-aware gains and the certified isolation and decision ranges."""
