//! Forward kinematics and point Jacobians, in `f64`.

use glam::{DAffine3, DMat3, DQuat, DVec3};

use super::model::{Joint, JointKind, RobotModel};

impl RobotModel {
    /// `root_T_link` for every link at configuration `q` (actuated values; with a floating wrist
    /// the root is the virtual `world` link, so these are world poses).
    ///
    /// Panics if `q.len() != self.actuated_len()` (a programming error: configurations come from
    /// [`RobotModel::configuration`]).
    pub fn forward(&self, q: &[f64]) -> Vec<DAffine3> {
        let mut poses = Vec::new();
        self.forward_into(q, &mut poses);
        poses
    }

    /// [`RobotModel::forward`] into `poses` (resized to the link count), for loops that run it
    /// every step without allocating.
    pub fn forward_into(&self, q: &[f64], poses: &mut Vec<DAffine3>) {
        assert_eq!(q.len(), self.actuated_len(), "configuration length");
        poses.clear();
        poses.resize(self.links.len(), DAffine3::IDENTITY);
        for joint in &self.joints {
            poses[joint.child] = joint.child_pose(poses[joint.parent], joint.value(q));
        }
    }

    /// Position (in the root frame) of `point` fixed in link `link`, and its Jacobian with respect
    /// to the actuated joints: one column `∂p/∂q_i` per configuration entry (mimic joints add
    /// their multiplier times their own contribution to their source's column).
    pub fn point_jacobian(&self, q: &[f64], link: usize, point: DVec3) -> (DVec3, Vec<DVec3>) {
        let (positions, jacobian) = self.points_jacobian(q, &[(link, point)]);
        let n = self.actuated_len();
        let columns = (0..n).map(|i| DVec3::new(jacobian[i], jacobian[n + i], jacobian[2 * n + i])).collect();
        (positions[0], columns)
    }

    /// Root-frame positions of `points` (`(link, offset in the link frame)`) at `q` and their
    /// Jacobian, row-major `3·P × actuated_len` (rows x, y, z of point 0, then point 1, …), from
    /// one forward pass: what Gauss–Newton solvers need per iteration.
    pub fn points_jacobian(&self, q: &[f64], points: &[(usize, DVec3)]) -> (Vec<DVec3>, Vec<f64>) {
        let poses = self.forward(q);
        let n = self.actuated_len();
        let mut jacobian = vec![0.0; 3 * points.len() * n];
        let mut positions = Vec::with_capacity(points.len());
        for (k, &(link, offset)) in points.iter().enumerate() {
            let p = poses[link].transform_point3(offset);
            positions.push(p);
            let mut current = link;
            while let Some(j) = self.links[current].parent_joint {
                let joint = &self.joints[j];
                if let Some((i, scale)) = joint.column() {
                    // The axis turns with the joint frame; the motion is about (or along) the axis
                    // through the joint frame's origin.
                    let contribution = joint.point_motion(&poses, p);
                    for axis_row in 0..3 {
                        jacobian[(3 * k + axis_row) * n + i] += scale * contribution[axis_row];
                    }
                }
                current = joint.parent;
            }
        }
        (positions, jacobian)
    }
}

impl RobotModel {
    /// The gradient with respect to the actuated joints of a scalar whose gradient with respect
    /// to points fixed on the links is known, given per link the sum of those point gradients
    /// `force[l] = Σ g` and their moment about the root origin `moment[l] = Σ p × g` (root frame,
    /// `poses` from [`RobotModel::forward`]).
    ///
    /// This is `Jᵀ g` without forming `J`: a revolute joint with axis `a` through `o` moves a point
    /// by `a × (p − o)`, so its entry is `a · (M − o × F)` over the links below it, a prismatic
    /// joint's is `a · F`. One pass over the joints, child before parent, sums the subtrees, so the
    /// cost is the number of points plus the number of joints rather than their product.
    pub fn gradient_from_link_forces(&self, poses: &[DAffine3], force: &[DVec3], moment: &[DVec3]) -> Vec<f64> {
        let (mut force, mut moment) = (force.to_vec(), moment.to_vec());
        let mut gradient = vec![0.0; self.actuated_len()];
        // `forward` visits joints parent before child, so the reverse order sees every subtree whole.
        for joint in self.joints.iter().rev() {
            let (f, m) = (force[joint.child], moment[joint.child]);
            if let Some((i, scale)) = joint.column() {
                let (axis, origin) = joint.world_axis(poses);
                gradient[i] += scale
                    * match joint.kind {
                        JointKind::Revolute | JointKind::Continuous => axis.dot(m - origin.cross(f)),
                        JointKind::Prismatic => axis.dot(f),
                        JointKind::Fixed => 0.0,
                    };
            }
            force[joint.parent] += f;
            moment[joint.parent] += m;
        }
        gradient
    }
}

impl Joint {
    /// `root_T_child` from `root_T_parent` at joint value `value`: `parent · origin · motion`,
    /// multiplied in that order, but only the parts of the last product that the motion can
    /// change are computed. A revolute motion has no translation, so the product keeps
    /// `parent · origin`'s translation; a prismatic motion has no rotation; a fixed joint has
    /// neither. Multiplying by those exact zeros and ones would give the same values (up to the
    /// sign of a zero) at twice the cost.
    #[inline]
    pub fn child_pose(&self, root_T_parent: DAffine3, value: f64) -> DAffine3 {
        let root_T_joint = root_T_parent * self.origin;
        match self.kind {
            JointKind::Revolute | JointKind::Continuous => DAffine3 {
                matrix3: root_T_joint.matrix3 * DMat3::from_quat(DQuat::from_axis_angle(self.axis, value)),
                translation: root_T_joint.translation,
            },
            JointKind::Prismatic => DAffine3 {
                matrix3: root_T_joint.matrix3,
                translation: root_T_joint.matrix3 * (self.axis * value) + root_T_joint.translation,
            },
            JointKind::Fixed => root_T_joint,
        }
    }
}

/// Forward kinematics for a loop whose configuration changes a few joints at a time (a
/// simulator holding a fixed wrist, fingers stopped at their limits): each call recomputes only
/// the poses below a joint whose value changed, so they are exactly those of
/// [`RobotModel::forward`].
#[derive(Clone, Debug, Default)]
pub struct ForwardCache {
    /// Per joint, its value at the last update (NaN before the first).
    values: Vec<f64>,
    /// Per link, `root_T_link` at the last update.
    poses: Vec<DAffine3>,
    /// Per link, whether the last update changed its pose.
    changed: Vec<bool>,
}

impl ForwardCache {
    /// Brings the poses to configuration `q` of `model` (always the same model). Panics as
    /// [`RobotModel::forward`].
    pub fn update(&mut self, model: &RobotModel, q: &[f64]) {
        assert_eq!(q.len(), model.actuated_len(), "configuration length");
        if self.values.len() != model.joints.len() {
            self.values = vec![f64::NAN; model.joints.len()];
            self.poses = vec![DAffine3::IDENTITY; model.links.len()];
            self.changed = vec![true; model.links.len()];
        } else {
            // The root stays put; every other link is set by its joint below.
            self.changed.fill(false);
        }
        for (joint, last) in model.joints.iter().zip(&mut self.values) {
            let value = joint.value(q);
            // A NaN value never equals itself, so it is recomputed (and propagates) every time.
            if self.changed[joint.parent] || value != *last {
                self.poses[joint.child] = joint.child_pose(self.poses[joint.parent], value);
                self.changed[joint.child] = true;
                *last = value;
            }
        }
    }

    /// `root_T_link` per link at the last update.
    pub fn poses(&self) -> &[DAffine3] {
        &self.poses
    }

    /// Whether the last update changed `link`'s pose (every link on the first).
    pub fn changed(&self, link: usize) -> bool {
        self.changed[link]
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
