"""A boat's helm for damn: a ``heading`` command space, its core and two behaviors.

Importing the package registers the kind; the core and the behaviors import it, so a
process that loads either has the kind registered before it builds a space.
"""

from damn.kinds import register_kind

HEADING = register_kind("heading", unit="rad", doc="heading over ground, CCW from east")
