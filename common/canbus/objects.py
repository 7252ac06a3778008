"""The CANopen object map of a moirs joint module, in one place (docs/can-protocol.md).

The simulator builds its modules' dictionaries from :func:`build_object_dictionary`, discovery
reads them with the same dictionary, and the actuator bus streams the CiA 402 objects through
the PDO mapping defined here. Names follow the specs (CiA 301, 305, 402) so that a reader can
look each one up.

Units on the wire (CiA 402 leaves them to the manufacturer):

- position (0x6064, 0x607A): :data:`POSITION_UNITS_PER_RAD` increments per radian (1 µrad);
- velocity (0x606C): :data:`VELOCITY_UNITS_PER_RAD_S` per rad/s (1 µrad/s);
- torque (0x6077): per mille of the motor rated torque 0x6076 (mN·m), as CiA 402 says;
- twists in the descriptor 0x2000: centi-degrees, INTEGER32, so any printed twist fits.
"""

from __future__ import annotations

from dataclasses import dataclass

import canopen
from canopen.objectdictionary import ODRecord, ODVariable, datatypes

from common.fabric.exceptions import CanProtocolError
from common.model.sequence import Unit

__all__ = [
    "COB_EMCY",
    "COB_HEARTBEAT",
    "COB_LSS_RX",
    "COB_LSS_TX",
    "COB_NMT",
    "COB_RPDO1",
    "COB_RPDO2",
    "COB_SDO_RX",
    "COB_SDO_TX",
    "COB_SYNC",
    "COB_TPDO1",
    "COB_TPDO2",
    "COMMUNICATION_CYCLE_PERIOD",
    "CONTROLWORD",
    "CS_CONFIGURE_NODE_ID",
    "CS_IDENTIFY_NON_CONFIGURED_REMOTE_SLAVE",
    "CS_IDENTIFY_NON_CONFIGURED_SLAVE",
    "CS_INQUIRE_NODE_ID",
    "CS_INQUIRE_PRODUCT_CODE",
    "CS_INQUIRE_REVISION_NUMBER",
    "CS_INQUIRE_SERIAL_NUMBER",
    "CS_INQUIRE_VENDOR_ID",
    "CS_STORE_CONFIGURATION",
    "CS_SWITCH_STATE_GLOBAL",
    "DEFAULT_HEARTBEAT_MS",
    "DESCRIPTOR",
    "DESCRIPTOR_KIND",
    "DESCRIPTOR_LINK_TYPE",
    "DESCRIPTOR_PIVOT",
    "DESCRIPTOR_PORT",
    "DESCRIPTOR_UNIT_TYPE",
    "DEVICE_NAME",
    "DEVICE_TYPE",
    "DEVICE_TYPE_CIA402_SERVO",
    "ERROR_REGISTER",
    "IDENTITY",
    "IDENTITY_PRODUCT_CODE",
    "IDENTITY_REVISION_NUMBER",
    "IDENTITY_SERIAL_NUMBER",
    "IDENTITY_VENDOR_ID",
    "INTERPOLATION_TIME_PERIOD",
    "LINK_NONE",
    "LINK_PLA_220",
    "LSS_CONFIGURATION_STATE",
    "LSS_WAITING_STATE",
    "MODES_OF_OPERATION",
    "MODES_OF_OPERATION_DISPLAY",
    "MODE_CSP",
    "MOTOR_RATED_TORQUE",
    "NODE_ID_UNCONFIGURED",
    "PDO_MAPS",
    "POSITION_ACTUAL_VALUE",
    "POSITION_UNITS_PER_RAD",
    "PRODUCER_HEARTBEAT_TIME",
    "PRODUCT_CODES",
    "REVISION_NUMBER",
    "RPDO1_COMMUNICATION",
    "RPDO1_MAPPING",
    "RPDO2_COMMUNICATION",
    "RPDO2_MAPPING",
    "STATUSWORD",
    "SUPPORTED_DRIVE_MODES",
    "SYNC_COB_ID",
    "TARGET_POSITION",
    "TORQUE_ACTUAL_VALUE",
    "TPDO1_COMMUNICATION",
    "TPDO1_MAPPING",
    "TPDO2_COMMUNICATION",
    "TPDO2_MAPPING",
    "TRANSMISSION_TYPE_EVENT",
    "TRANSMISSION_TYPE_SYNC",
    "VELOCITY_ACTUAL_VALUE",
    "VELOCITY_UNITS_PER_RAD_S",
    "VENDOR_ID",
    "ModuleDescriptor",
    "ModuleIdentity",
    "PdoMap",
    "build_object_dictionary",
    "kind_of_product_code",
]

# -- CiA 301 communication objects (COB-IDs, 11-bit; node-relative ones add the node id) ----
COB_NMT = 0x000
COB_SYNC = 0x080
COB_EMCY = 0x080
COB_TPDO1 = 0x180
COB_RPDO1 = 0x200
COB_TPDO2 = 0x280
COB_RPDO2 = 0x300
COB_SDO_TX = 0x580  #: server -> client, i.e. module -> master
COB_SDO_RX = 0x600  #: client -> server
COB_HEARTBEAT = 0x700
COB_LSS_TX = 0x7E5  #: LSS master -> slaves
COB_LSS_RX = 0x7E4  #: LSS slave -> master

# -- CiA 301 objects ----------------------------------------------------------------------
DEVICE_TYPE = 0x1000
DEVICE_TYPE_CIA402_SERVO = 0x00020192  #: profile 402 (0x192), servo drive (0x0002)
ERROR_REGISTER = 0x1001
SYNC_COB_ID = 0x1005
COMMUNICATION_CYCLE_PERIOD = 0x1006  #: µs
DEVICE_NAME = 0x1008
PRODUCER_HEARTBEAT_TIME = 0x1017  #: ms, 0 = off
IDENTITY = 0x1018
IDENTITY_VENDOR_ID = 1
IDENTITY_PRODUCT_CODE = 2
IDENTITY_REVISION_NUMBER = 3
IDENTITY_SERIAL_NUMBER = 4
RPDO1_COMMUNICATION, RPDO2_COMMUNICATION = 0x1400, 0x1401
RPDO1_MAPPING, RPDO2_MAPPING = 0x1600, 0x1601
TPDO1_COMMUNICATION, TPDO2_COMMUNICATION = 0x1800, 0x1801
TPDO1_MAPPING, TPDO2_MAPPING = 0x1A00, 0x1A01
TRANSMISSION_TYPE_SYNC = 1  #: synchronous, every SYNC
TRANSMISSION_TYPE_EVENT = 255  #: asynchronous, manufacturer/event driven

DEFAULT_HEARTBEAT_MS = 100

# Not a CiA-assigned vendor id ("MOIR"): replace it with a real one before building hardware.
VENDOR_ID = 0x4D4F4952
#: kind -> 0x1018:2; the same values as ``product_code`` in the catalogue ("KA75", "KA58")
PRODUCT_CODES: dict[str, int] = {"H": 0x4B413735, "L": 0x4B413538}
REVISION_NUMBER = 0x00010000  #: major 1, minor 0

# -- manufacturer object: the module descriptor, written once by the assembler --------------
DESCRIPTOR = 0x2000
DESCRIPTOR_KIND = 1  #: UNSIGNED8, ASCII of the kind letter: 0x48 'H', 0x4C 'L'
DESCRIPTOR_UNIT_TYPE = 2  #: UNSIGNED8, k of design.md §1 (1..4)
DESCRIPTOR_PIVOT = 3  #: INTEGER32, pivot twist alpha_t2 in centi-degrees
DESCRIPTOR_PORT = 4  #: INTEGER32, port twist alpha_t1 in centi-degrees
DESCRIPTOR_LINK_TYPE = 5  #: UNSIGNED8, LINK_NONE or LINK_PLA_220
LINK_NONE = 0
LINK_PLA_220 = 1  #: the 0.22 m PLA link module of unit types 3 and 4

# -- CiA 402 drive objects (cyclic synchronous position) ------------------------------------
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
MODES_OF_OPERATION = 0x6060
MODES_OF_OPERATION_DISPLAY = 0x6061
MODE_CSP = 8
POSITION_ACTUAL_VALUE = 0x6064
VELOCITY_ACTUAL_VALUE = 0x606C
MOTOR_RATED_TORQUE = 0x6076  #: mN·m
TORQUE_ACTUAL_VALUE = 0x6077  #: per mille of 0x6076
TARGET_POSITION = 0x607A
INTERPOLATION_TIME_PERIOD = 0x60C2  #: sub 1 value, sub 2 index: period = value * 10**index s
SUPPORTED_DRIVE_MODES = 0x6502
POSITION_UNITS_PER_RAD = 1_000_000
VELOCITY_UNITS_PER_RAD_S = 1_000_000

# -- CiA 305 LSS command specifiers used by moirs ------------------------------------------
CS_SWITCH_STATE_GLOBAL = 0x04
CS_CONFIGURE_NODE_ID = 0x11
CS_STORE_CONFIGURATION = 0x17
CS_IDENTIFY_NON_CONFIGURED_REMOTE_SLAVE = 0x4C
CS_IDENTIFY_NON_CONFIGURED_SLAVE = 0x50
CS_INQUIRE_VENDOR_ID = 0x5A
CS_INQUIRE_PRODUCT_CODE = 0x5B
CS_INQUIRE_REVISION_NUMBER = 0x5C
CS_INQUIRE_SERIAL_NUMBER = 0x5D
CS_INQUIRE_NODE_ID = 0x5E
LSS_WAITING_STATE = 0x00
LSS_CONFIGURATION_STATE = 0x01
NODE_ID_UNCONFIGURED = 0xFF

_RATED_TORQUE_MNM = {"H": 12_000, "L": 3_600}  # design.md §2, nominal torque


def kind_of_product_code(product_code: int) -> str:
    """The module kind ('H' or 'L') of an identity product code."""
    for kind, code in PRODUCT_CODES.items():
        if code == product_code:
            return kind
    known = ", ".join(f"{k}=0x{c:08X}" for k, c in PRODUCT_CODES.items())
    raise CanProtocolError(f"unknown product code 0x{product_code:08X} (expected one of {known})")


@dataclass(frozen=True, slots=True)
class ModuleIdentity:
    """CiA 301 identity object 0x1018, which is also the module's LSS address."""

    vendor_id: int
    product_code: int
    revision_number: int
    serial_number: int

    @property
    def serial(self) -> str:
        """The serial as printed on the module and published by discovery."""
        return f"{self.serial_number:08X}"


@dataclass(frozen=True, slots=True)
class ModuleDescriptor:
    """Object 0x2000 as integers on the wire; see :meth:`from_unit` for the mapping."""

    kind: str
    unit_type: int
    pivot_cdeg: int = 0
    port_cdeg: int = 0
    link_type: int = LINK_NONE

    @classmethod
    def from_unit(
        cls, kind: str, unit_type: int, pivot_deg: float, port_deg: float
    ) -> ModuleDescriptor:
        link = LINK_PLA_220 if unit_type in (3, 4) else LINK_NONE
        return cls(kind, unit_type, round(pivot_deg * 100), round(port_deg * 100), link)

    @property
    def pivot_deg(self) -> float:
        return self.pivot_cdeg / 100

    @property
    def port_deg(self) -> float:
        return self.port_cdeg / 100

    @property
    def unit(self) -> Unit:
        """The unit of the sequence notation that this descriptor describes."""
        return Unit(self.kind, self.unit_type, self.pivot_deg, self.port_deg)


@dataclass(frozen=True, slots=True)
class PdoMap:
    """One PDO: its communication and mapping objects, COB-ID base and mapped (index, sub, bits)."""

    communication: int
    mapping: int
    cob_base: int
    transmission_type: int
    entries: tuple[tuple[int, int, int], ...]

    @property
    def dlc(self) -> int:
        return sum(bits for _, _, bits in self.entries) // 8


#: the default mapping (docs/can-protocol.md §PDO): RPDO1 target, TPDO1 position+velocity,
#: TPDO2 torque+statusword, all on SYNC; RPDO2 carries the controlword on change.
PDO_MAPS: dict[str, PdoMap] = {
    "RPDO1": PdoMap(
        RPDO1_COMMUNICATION,
        RPDO1_MAPPING,
        COB_RPDO1,
        TRANSMISSION_TYPE_SYNC,
        ((TARGET_POSITION, 0, 32),),
    ),
    "RPDO2": PdoMap(
        RPDO2_COMMUNICATION,
        RPDO2_MAPPING,
        COB_RPDO2,
        TRANSMISSION_TYPE_EVENT,
        ((CONTROLWORD, 0, 16),),
    ),
    "TPDO1": PdoMap(
        TPDO1_COMMUNICATION,
        TPDO1_MAPPING,
        COB_TPDO1,
        TRANSMISSION_TYPE_SYNC,
        ((POSITION_ACTUAL_VALUE, 0, 32), (VELOCITY_ACTUAL_VALUE, 0, 32)),
    ),
    "TPDO2": PdoMap(
        TPDO2_COMMUNICATION,
        TPDO2_MAPPING,
        COB_TPDO2,
        TRANSMISSION_TYPE_SYNC,
        ((TORQUE_ACTUAL_VALUE, 0, 16), (STATUSWORD, 0, 16)),
    ),
}


def _var(
    index: int,
    sub: int,
    name: str,
    data_type: int,
    default: int | str,
    access: str = "rw",
    pdo: bool = False,
) -> ODVariable:
    var = ODVariable(name, index, sub)
    var.data_type = data_type
    var.access_type = access
    var.default = default  # type: ignore[assignment]
    var.pdo_mappable = pdo
    return var


def _record(index: int, name: str, members: list[ODVariable]) -> ODRecord:
    record = ODRecord(name, index)
    count = _var(index, 0, "Highest sub-index supported", datatypes.UNSIGNED8, len(members), "ro")
    record.add_member(count)
    for member in members:
        record.add_member(member)
    return record


def _pdo_objects(pdo: PdoMap, node_id: int) -> list[ODRecord]:
    u8, u32 = datatypes.UNSIGNED8, datatypes.UNSIGNED32
    comm = _record(
        pdo.communication,
        f"PDO communication 0x{pdo.communication:04X}",
        [
            _var(pdo.communication, 1, "COB-ID", u32, pdo.cob_base + node_id),
            _var(pdo.communication, 2, "Transmission type", u8, pdo.transmission_type),
        ],
    )
    mapped = [
        _var(pdo.mapping, i + 1, f"Mapped object {i + 1}", u32, (index << 16) | (sub << 8) | bits)
        for i, (index, sub, bits) in enumerate(pdo.entries)
    ]
    return [comm, _record(pdo.mapping, f"PDO mapping 0x{pdo.mapping:04X}", mapped)]


def build_object_dictionary(
    identity: ModuleIdentity | None = None,
    descriptor: ModuleDescriptor | None = None,
    *,
    node_id: int = 0,
    heartbeat_ms: int = DEFAULT_HEARTBEAT_MS,
) -> canopen.ObjectDictionary:
    """One joint module's dictionary; without identity or descriptor, a generic one."""
    kind = descriptor.kind if descriptor else "H"
    identity = identity or ModuleIdentity(VENDOR_ID, PRODUCT_CODES[kind], REVISION_NUMBER, 0)
    descriptor = descriptor or ModuleDescriptor(kind, 1)
    u8, u16, u32 = datatypes.UNSIGNED8, datatypes.UNSIGNED16, datatypes.UNSIGNED32
    i8, i16, i32 = datatypes.INTEGER8, datatypes.INTEGER16, datatypes.INTEGER32
    od = canopen.ObjectDictionary()
    od.node_id = node_id or None
    od.add_object(_var(DEVICE_TYPE, 0, "Device type", u32, DEVICE_TYPE_CIA402_SERVO, "ro"))
    od.add_object(_var(ERROR_REGISTER, 0, "Error register", u8, 0, "ro"))
    od.add_object(_var(SYNC_COB_ID, 0, "COB-ID SYNC", u32, COB_SYNC))
    od.add_object(_var(COMMUNICATION_CYCLE_PERIOD, 0, "Communication cycle period", u32, 0))
    od.add_object(
        _var(
            DEVICE_NAME,
            0,
            "Manufacturer device name",
            datatypes.VISIBLE_STRING,
            f"moirs {kind} joint",
            "const",
        )
    )
    od.add_object(_var(PRODUCER_HEARTBEAT_TIME, 0, "Producer heartbeat time", u16, heartbeat_ms))
    od.add_object(
        _record(
            IDENTITY,
            "Identity object",
            [
                _var(IDENTITY, IDENTITY_VENDOR_ID, "Vendor-ID", u32, identity.vendor_id, "ro"),
                _var(
                    IDENTITY,
                    IDENTITY_PRODUCT_CODE,
                    "Product code",
                    u32,
                    identity.product_code,
                    "ro",
                ),
                _var(
                    IDENTITY,
                    IDENTITY_REVISION_NUMBER,
                    "Revision number",
                    u32,
                    identity.revision_number,
                    "ro",
                ),
                _var(
                    IDENTITY,
                    IDENTITY_SERIAL_NUMBER,
                    "Serial number",
                    u32,
                    identity.serial_number,
                    "ro",
                ),
            ],
        )
    )
    for pdo in PDO_MAPS.values():
        for obj in _pdo_objects(pdo, node_id):
            od.add_object(obj)
    od.add_object(
        _record(
            DESCRIPTOR,
            "Module descriptor",
            [
                _var(DESCRIPTOR, DESCRIPTOR_KIND, "Kind", u8, ord(descriptor.kind)),
                _var(DESCRIPTOR, DESCRIPTOR_UNIT_TYPE, "Unit type", u8, descriptor.unit_type),
                _var(DESCRIPTOR, DESCRIPTOR_PIVOT, "Pivot twist", i32, descriptor.pivot_cdeg),
                _var(DESCRIPTOR, DESCRIPTOR_PORT, "Port twist", i32, descriptor.port_cdeg),
                _var(DESCRIPTOR, DESCRIPTOR_LINK_TYPE, "Link type", u8, descriptor.link_type),
            ],
        )
    )
    od.add_object(_var(CONTROLWORD, 0, "Controlword", u16, 0, "rw", pdo=True))
    od.add_object(_var(STATUSWORD, 0, "Statusword", u16, 0, "ro", pdo=True))
    od.add_object(_var(MODES_OF_OPERATION, 0, "Modes of operation", i8, MODE_CSP, "rw", pdo=True))
    od.add_object(
        _var(
            MODES_OF_OPERATION_DISPLAY,
            0,
            "Modes of operation display",
            i8,
            MODE_CSP,
            "ro",
            pdo=True,
        )
    )
    od.add_object(_var(POSITION_ACTUAL_VALUE, 0, "Position actual value", i32, 0, "ro", True))
    od.add_object(_var(VELOCITY_ACTUAL_VALUE, 0, "Velocity actual value", i32, 0, "ro", True))
    od.add_object(
        _var(MOTOR_RATED_TORQUE, 0, "Motor rated torque", u32, _RATED_TORQUE_MNM.get(kind, 0), "ro")
    )
    od.add_object(_var(TORQUE_ACTUAL_VALUE, 0, "Torque actual value", i16, 0, "ro", pdo=True))
    od.add_object(_var(TARGET_POSITION, 0, "Target position", i32, 0, "rw", pdo=True))
    od.add_object(
        _record(
            INTERPOLATION_TIME_PERIOD,
            "Interpolation time period",
            [
                _var(INTERPOLATION_TIME_PERIOD, 1, "Interpolation time period value", u8, 4),
                _var(INTERPOLATION_TIME_PERIOD, 2, "Interpolation time index", i8, -3),
            ],
        )
    )
    od.add_object(
        _var(SUPPORTED_DRIVE_MODES, 0, "Supported drive modes", u32, 1 << (MODE_CSP - 1), "ro")
    )
    return od
