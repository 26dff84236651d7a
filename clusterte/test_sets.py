"""The names of the evaluation's test sets (the ``test_set`` column of every action table)."""

#: New draws of the fleet's hidden situations.
SEEN = "seen"
#: Conditions no fleet robot met.
NOVEL = "novel"
#: Seen cases whose fleet methods adapt with a model fitted without their situation (#22).
LEFT_OUT = "left_out"
#: Each case's intact robot with the intact prior (the denominator of capability recovered).
REFERENCE = "reference"
