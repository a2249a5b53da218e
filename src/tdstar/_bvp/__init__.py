"""The boundary-value layer: `BVP` with its ends (`Fixed`, `FreeTime`), the
`Solution` that every solver returns and that serves as the next guess, and the
turning of guesses into node arrays before anything is compiled.
"""
