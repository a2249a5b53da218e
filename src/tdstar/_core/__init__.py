"""The ground floor: checks of user input, result codes and errors, array types, the
round-off stop for trust regions, the one implicit solve, and how programs are traced
and compiled. Every other layer may import from here; this folder imports from none.
"""
