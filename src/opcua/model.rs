//! The information model: the `Tiltcam` object under Objects, in the
//! namespace `urn:tiltcam:<serial>`, with the measurement's variables, the
//! alarms, the DI-style identification and the three methods. Every node id
//! is a string id `Tiltcam.<Name>` in that namespace, and every browse name
//! is there too, except the standard properties' (EURange,
//! EngineeringUnits, EnumValues, ValueAsText, OutputArguments), which are
//! namespace 0's as the specification names them (a client's percent
//! deadband looks EURange up by that name). docs/opcua.md shows the tree.

use super::quality::DeviceHealth;
use crate::messages::{AlarmCode, InvalidReason};
use opcua::nodes::{AccessLevel, EventNotifier, MethodBuilder, ObjectBuilder, VariableBuilder};
use opcua::server::address_space::AddressSpace;
use opcua::types::{
    Argument, DataTypeId, EUInformation, EnumValueType, LocalizedText, NodeId, ObjectId, ObjectTypeId, QualifiedName,
    Range, VariableTypeId, Variant, VariantScalarTypeId,
};

/// UNECE Recommendation 20 units, as OPC 10000-8 encodes them.
pub const UNECE_NAMESPACE: &str = "http://www.opcfoundation.org/UA/units/un/cefact";

/// The UnitId of a UNECE common code: its characters' bytes, big-endian ("DD" = 0x4444).
pub fn unece_unit_id(code: &str) -> i32 {
    code.bytes().fold(0i32, |id, b| (id << 8) | b as i32)
}

/// The variables a measurement updates, each frame.
pub const MEASUREMENT_VARIABLES: [&str; 12] = [
    "TiltX",
    "TiltY",
    "SigmaX",
    "SigmaY",
    "Valid",
    "InvalidReason",
    "FrameSeq",
    "LatencyUs",
    "Inliers",
    "Keyframe",
    "ReferenceEpoch",
    "Heartbeat",
];

/// The methods; each goes through the supervisor's dispatch like the PLC's commands.
pub const METHODS: [&str; 3] = ["ReReference", "ForceKeyframe", "AckAlarms"];

/// What the identification says.
pub struct Identity {
    pub manufacturer: String,
    pub model: String,
    pub serial: String,
    pub software_revision: String,
    /// TiltX and TiltY's EURange: ± this many degrees.
    pub range_deg: f64,
}

/// The node ids the server updates.
pub struct Nodes {
    pub ns: u16,
    pub device: NodeId,
    pub tilt_x: NodeId,
    pub tilt_y: NodeId,
    pub sigma_x: NodeId,
    pub sigma_y: NodeId,
    pub valid: NodeId,
    pub invalid_reason: NodeId,
    pub invalid_reason_text: NodeId,
    pub frame_seq: NodeId,
    pub latency_us: NodeId,
    pub inliers: NodeId,
    pub keyframe: NodeId,
    pub reference_epoch: NodeId,
    pub heartbeat: NodeId,
    pub alarm_code: NodeId,
    pub alarm_code_text: NodeId,
    pub active_alarms: NodeId,
    pub device_health: NodeId,
    pub device_health_text: NodeId,
    pub methods: [NodeId; 3],
}

/// The string node id `Tiltcam.<name>` (the device itself is `Tiltcam`).
pub fn node_id(ns: u16, name: &str) -> NodeId {
    match name {
        "" => NodeId::new(ns, "Tiltcam"),
        n => NodeId::new(ns, format!("Tiltcam.{n}")),
    }
}

fn text(s: &str) -> LocalizedText {
    LocalizedText::new("", s)
}

/// A read-only variable of the device, browse name in our namespace.
fn variable(ns: u16, parent: &NodeId, name: &str, data_type: DataTypeId, value: Variant) -> VariableBuilder {
    VariableBuilder::new(&node_id(ns, name), QualifiedName::new(ns, name), name)
        .component_of(parent.clone())
        .data_type(data_type)
        .value(value)
        .access_level(AccessLevel::CURRENT_READ)
        .user_access_level(AccessLevel::CURRENT_READ)
        .minimum_sampling_interval(0.0)
}

/// A standard property (browse name in namespace 0) of the variable
/// `parent`: node id `Tiltcam.<parent>.<name>`.
fn property(
    address_space: &mut AddressSpace,
    ns: u16,
    parent: &str,
    (name, data_type): (&str, DataTypeId),
    value: Variant,
) -> NodeId {
    let id = node_id(ns, &format!("{parent}.{name}"));
    let rank = if matches!(value, Variant::Array(_)) { 1 } else { -1 };
    VariableBuilder::new(&id, QualifiedName::new(0, name), name)
        .value_rank(rank)
        .property_of(node_id(ns, parent))
        .has_type_definition(VariableTypeId::PropertyType)
        .data_type(data_type)
        .value(value)
        .access_level(AccessLevel::CURRENT_READ)
        .user_access_level(AccessLevel::CURRENT_READ)
        .insert(address_space);
    id
}

/// An AnalogItemType variable in degrees, with its EURange and EngineeringUnits.
fn analog(address_space: &mut AddressSpace, ns: u16, parent: &NodeId, name: &str, range: (f64, f64), what: &str) {
    variable(ns, parent, name, DataTypeId::Double, Variant::from(0.0f64))
        .has_type_definition(VariableTypeId::AnalogItemType)
        .description(text(what))
        .insert(address_space);
    let eu_range = Range { low: range.0, high: range.1 };
    property(address_space, ns, name, ("EURange", DataTypeId::Range), Variant::from(eu_range));
    let degree = EUInformation {
        namespace_uri: UNECE_NAMESPACE.into(),
        unit_id: unece_unit_id("DD"),
        display_name: text("°"),
        description: text("degree [unit of angle]"),
    };
    property(address_space, ns, name, ("EngineeringUnits", DataTypeId::EUInformation), Variant::from(degree));
}

/// A MultiStateValueDiscreteType variable: an integer code with the name
/// and meaning of every value (EnumValues) and the current one's name (ValueAsText).
fn discrete(
    address_space: &mut AddressSpace,
    ns: u16,
    parent: &NodeId,
    (name, what): (&str, &str),
    (data_type, initial): (DataTypeId, Variant),
    values: &[(i64, &str, &str)],
) -> NodeId {
    variable(ns, parent, name, data_type, initial)
        .has_type_definition(VariableTypeId::MultiStateValueDiscreteType)
        .description(text(what))
        .insert(address_space);
    let enum_values: Vec<Variant> = values
        .iter()
        .map(|&(value, display, meaning)| {
            Variant::from(EnumValueType { value, display_name: text(display), description: text(meaning) })
        })
        .collect();
    let enum_values = Variant::from((VariantScalarTypeId::ExtensionObject, enum_values));
    property(address_space, ns, name, ("EnumValues", DataTypeId::EnumValueType), enum_values);
    let first = values.first().map_or("", |v| v.1);
    property(address_space, ns, name, ("ValueAsText", DataTypeId::LocalizedText), Variant::from(text(first)))
}

/// Put the whole model into `address_space`, namespace index `ns`.
pub fn build(address_space: &mut AddressSpace, ns: u16, who: &Identity) -> Nodes {
    let device = node_id(ns, "");
    ObjectBuilder::new(&device, QualifiedName::new(ns, "Tiltcam"), "Tiltcam")
        .organized_by(ObjectId::ObjectsFolder)
        .has_type_definition(ObjectTypeId::BaseObjectType)
        // Its alarms are events on it (events.rs).
        .event_notifier(EventNotifier::SUBSCRIBE_TO_EVENTS)
        .description(text("Vision inclinometer: the platform's tilt from a fixed camera, every frame"))
        .insert(address_space);
    let r = who.range_deg;
    analog(
        address_space,
        ns,
        &device,
        "TiltX",
        (-r, r),
        "Tilt about the platform's x axis; the last valid value while StatusCode is not Good",
    );
    analog(
        address_space,
        ns,
        &device,
        "TiltY",
        (-r, r),
        "Tilt about the platform's y axis; the last valid value while StatusCode is not Good",
    );
    analog(address_space, ns, &device, "SigmaX", (0.0, r), "One standard deviation of TiltX");
    analog(address_space, ns, &device, "SigmaY", (0.0, r), "One standard deviation of TiltY");
    let plain = [
        ("Valid", DataTypeId::Boolean, Variant::from(false), "The measurement may be used (register status bit 0)"),
        ("FrameSeq", DataTypeId::UInt64, Variant::from(0u64), "Sequence number of the measured frame"),
        ("LatencyUs", DataTypeId::UInt32, Variant::from(0u32), "Capture -> handed to this server's subscriptions, µs"),
        ("Inliers", DataTypeId::UInt16, Variant::from(0u16), "Correspondences used"),
        (
            "Keyframe",
            DataTypeId::Boolean,
            Variant::from(false),
            "Measured on a keyframe (ORB + matching), else tracked",
        ),
        (
            "ReferenceEpoch",
            DataTypeId::UInt32,
            Variant::from(0u32),
            "The level it is a tilt from: 1 at start, +1 per re-reference",
        ),
        ("Heartbeat", DataTypeId::UInt16, Variant::from(0u16), "+1 with every update this server publishes, wraps"),
    ];
    for (name, data_type, value, what) in plain {
        variable(ns, &device, name, data_type, value).description(text(what)).insert(address_space);
    }
    let reasons: Vec<(i64, &str, &str)> = InvalidReason::ALL.iter().map(|r| (r.code() as i64, r.name(), "")).collect();
    let invalid_reason_text = discrete(
        address_space,
        ns,
        &device,
        ("InvalidReason", "0 when valid, else why not (the register map's invalid reasons)"),
        (DataTypeId::UInt16, Variant::from(0u16)),
        &reasons,
    );
    let map = crate::plc::map::register_map();
    let mut alarms: Vec<(i64, &str, &str)> = vec![(0, AlarmCode::None.name(), "no alarm")];
    alarms.extend(map.alarm_codes.iter().map(|a| (a.code as i64, a.name, a.raised_when)));
    let alarm_code_text = discrete(
        address_space,
        ns,
        &device,
        ("AlarmCode", "0 none, else the most severe active alarm (register alarm_code)"),
        (DataTypeId::UInt16, Variant::from(0u16)),
        &alarms,
    );
    variable(ns, &device, "ActiveAlarms", DataTypeId::String, Variant::from(Vec::<String>::new()))
        .value_rank(1)
        .description(text("The alarm groups active now: the register map's status bits 3-8 by name"))
        .insert(address_space);
    let identification = [
        ("Manufacturer", DataTypeId::LocalizedText, Variant::from(text(&who.manufacturer))),
        ("Model", DataTypeId::LocalizedText, Variant::from(text(&who.model))),
        ("SerialNumber", DataTypeId::String, Variant::from(who.serial.as_str())),
        ("SoftwareRevision", DataTypeId::String, Variant::from(who.software_revision.as_str())),
    ];
    for (name, data_type, value) in identification {
        variable(ns, &device, name, data_type, value).insert(address_space);
    }
    let health: Vec<(i64, &str, &str)> = DeviceHealth::ALL.iter().map(|h| (*h as i64, h.name(), h.meaning())).collect();
    let device_health_text = discrete(
        address_space,
        ns,
        &device,
        ("DeviceHealth", "OPC 10000-100 DeviceHealthEnumeration, from the alarms"),
        (DataTypeId::Int32, Variant::from(0i32)),
        &health,
    );
    let methods = METHODS.map(|name| {
        let id = node_id(ns, name);
        let result = Argument {
            name: "Result".into(),
            data_type: DataTypeId::String.into(),
            value_rank: -1,
            array_dimensions: None,
            description: text("What the appliance answered"),
        };
        MethodBuilder::new(&id, QualifiedName::new(ns, name), name)
            .component_of(device.clone())
            .executable(true)
            .user_executable(true)
            .output_args(address_space, &node_id(ns, &format!("{name}.OutputArguments")), &[result])
            .insert(address_space);
        id
    });
    Nodes {
        ns,
        tilt_x: node_id(ns, "TiltX"),
        tilt_y: node_id(ns, "TiltY"),
        sigma_x: node_id(ns, "SigmaX"),
        sigma_y: node_id(ns, "SigmaY"),
        valid: node_id(ns, "Valid"),
        invalid_reason: node_id(ns, "InvalidReason"),
        invalid_reason_text,
        frame_seq: node_id(ns, "FrameSeq"),
        latency_us: node_id(ns, "LatencyUs"),
        inliers: node_id(ns, "Inliers"),
        keyframe: node_id(ns, "Keyframe"),
        reference_epoch: node_id(ns, "ReferenceEpoch"),
        heartbeat: node_id(ns, "Heartbeat"),
        alarm_code: node_id(ns, "AlarmCode"),
        alarm_code_text,
        active_alarms: node_id(ns, "ActiveAlarms"),
        device_health: node_id(ns, "DeviceHealth"),
        device_health_text,
        methods,
        device,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_unece_code_is_its_bytes() {
        assert_eq!(unece_unit_id("DD"), 0x4444);
        assert_eq!(unece_unit_id("CEL"), 4408652, "OPC 10000-8's example: degree Celsius");
    }
}
