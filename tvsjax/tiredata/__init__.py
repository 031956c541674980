"""Tire data, the layer above the car model: loading Calspan/TTC test files (`ttc`), synthetic
test runs from a known truth tire (`synthetic`), and fitting PER's tire model to data (`fit`).
Imports only the car layer (`tvsjax.tire`) below it."""
