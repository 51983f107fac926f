//! Forward kinematics and point Jacobians, in `f64`.

use glam::{DAffine3, DQuat, DVec3};

use super::model::{JointKind, JointSource, RobotModel};

impl RobotModel {
    /// `root_T_link` for every link at configuration `q` (actuated values; with a floating wrist
    /// the root is the virtual `world` link, so these are world poses).
    ///
    /// Panics if `q.len() != self.actuated_len()` (a programming error: configurations come from
    /// [`RobotModel::configuration`]).
    pub fn forward(&self, q: &[f64]) -> Vec<DAffine3> {
        assert_eq!(q.len(), self.actuated_len(), "configuration length");
        let values = self.joint_values(q);
        let mut poses = vec![DAffine3::IDENTITY; self.links.len()];
        for (joint, &value) in self.joints.iter().zip(&values) {
            poses[joint.child] = poses[joint.parent] * joint.origin * joint_motion(joint.kind, joint.axis, value);
        }
        poses
    }

    /// Position (in the root frame) of `point` fixed in link `link`, and its Jacobian with respect
    /// to the actuated joints: one column `∂p/∂q_i` per configuration entry (mimic joints add
    /// their multiplier times their own contribution to their source's column).
    pub fn point_jacobian(&self, q: &[f64], link: usize, point: DVec3) -> (DVec3, Vec<DVec3>) {
        let poses = self.forward(q);
        let p = poses[link].transform_point3(point);
        let mut columns = vec![DVec3::ZERO; self.actuated_len()];
        let mut current = link;
        while let Some(j) = self.links[current].parent_joint {
            let joint = &self.joints[j];
            let (column, scale) = match joint.source {
                JointSource::Fixed => (None, 0.0),
                JointSource::Actuated(i) => (Some(i), 1.0),
                JointSource::Mimic { actuated, multiplier, .. } => (Some(actuated), multiplier),
            };
            if let Some(i) = column {
                // The joint frame in the root frame; the axis turns with it, the motion is about
                // (or along) the axis through the joint frame's origin.
                let frame = poses[joint.parent] * joint.origin;
                let axis = frame.matrix3 * joint.axis;
                let contribution = match joint.kind {
                    JointKind::Revolute | JointKind::Continuous => axis.cross(p - frame.translation),
                    JointKind::Prismatic => axis,
                    JointKind::Fixed => DVec3::ZERO,
                };
                columns[i] += scale * contribution;
            }
            current = joint.parent;
        }
        (p, columns)
    }
}

/// `joint_T_child` of a joint of `kind` about/along unit `axis` at `value`.
pub fn joint_motion(kind: JointKind, axis: DVec3, value: f64) -> DAffine3 {
    match kind {
        JointKind::Revolute | JointKind::Continuous => DAffine3::from_quat(DQuat::from_axis_angle(axis, value)),
        JointKind::Prismatic => DAffine3::from_translation(axis * value),
        JointKind::Fixed => DAffine3::IDENTITY,
    }
}
