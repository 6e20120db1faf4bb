"""The rig side of the delay push: a reference real-time controller and emulator of the cart-pendulum
rig (1 kHz loop, two feedback delay buffers), its wire protocol (``hw/PROTOCOL.md``) and its
append-only audit log. The folder is ``hw/``; it installs as the package ``jaxctcr_rig`` (a top-level
``hw`` in users' environments could shadow or be shadowed). Start it with
``python -m jaxctcr_rig.rig --port PORT --key-file KEY``.
"""

from ._audit import AuditLog as AuditLog, AuditLogError as AuditLogError, LogVerifyError as LogVerifyError
from ._audit import check_log as check_log, read_log as read_log, verify_log as verify_log
from ._emulator import InForce as InForce, Rig as Rig, RigConfig as RigConfig, Session as Session
