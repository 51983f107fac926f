//! Pictures show what is where: pixels checked at the projections of known hand and object points.

use std::collections::BTreeMap;

use glam::{DAffine3, DVec3, Vec3};

use super::*;
use crate::Backend;
use crate::robot::{Hand, LoadOptions};

fn leap() -> Hand {
    Hand::bundled("leap", &LoadOptions { floating_wrist: true, ..Default::default() }).unwrap()
}

/// LEAP open, its wrist `offset` from the origin.
fn hand_at(hand: &Hand, offset: DVec3) -> Vec<f64> {
    let values = BTreeMap::from([
        ("wrist_tx".to_string(), offset.x),
        ("wrist_ty".to_string(), offset.y),
        ("wrist_tz".to_string(), offset.z),
    ]);
    hand.model.configuration(&values).unwrap()
}

fn pixel(image: &Image8, x: f64, y: f64) -> [u8; 3] {
    let k = 3 * (y.floor() as usize * image.width as usize + x.floor() as usize);
    [image.data[k], image.data[k + 1], image.data[k + 2]]
}

/// The hand's surface point nearest the camera of `view`: nothing of the hand hides it.
fn nearest_hand_point(hand: &Hand, q: &[f64], view: &View, framing: &Framing, size: u32) -> DVec3 {
    let points =
        hand.model.surface_points(&SurfaceOptions { count: 512, source: SurfaceSource::Visual, seed: 0 }).unwrap();
    let poses = hand.model.forward(q);
    points
        .iter()
        .map(|p| poses[p.link as usize].transform_point3(DVec3::from_array(p.position.map(f64::from))))
        .min_by(|a, b| {
            let depth = |p: &DVec3| view.project(framing, size, *p).unwrap().2;
            depth(a).total_cmp(&depth(b))
        })
        .unwrap()
}

#[test]
fn a_picture_shows_the_object_and_the_hand_where_they_are() {
    let hand = leap();
    let q = hand_at(&hand, DVec3::new(0.16, 0.0, 0.0));
    let cube = TriMesh::cuboid(Vec3::splat(0.06));
    let sdf = object_distance_grid(&cube, "cube").unwrap();
    let (scene, _, _, contacts) = hand_with_object(&hand.model, &q, &cube, &sdf, DAffine3::IDENTITY).unwrap();
    assert_eq!((contacts.touching, contacts.inside), (0, 0), "the hand is clear of the cube: {contacts:?}");
    let framing = scene.framing().unwrap();
    let size = 200;
    // From −y, level: +x to the right, the cube left of the hand.
    let view = View { azimuth_deg: -90.0, elevation_deg: 0.0, label: String::new() };
    let image = scene.render(&Backend::Cpu, std::slice::from_ref(&view), &framing, size).unwrap().remove(0);
    let (cx, cy, _) = view.project(&framing, size, DVec3::ZERO).unwrap();
    let [r, g, b] = pixel(&image, cx, cy);
    assert!(u16::from(r) > u16::from(b) + 40 && g > b, "object colour at the cube's centre, got {:?}", [r, g, b]);
    let on_hand = nearest_hand_point(&hand, &q, &view, &framing, size);
    let (hx, hy, _) = view.project(&framing, size, on_hand).unwrap();
    assert!(hx > cx, "the hand is right of the cube in this view ({hx} vs {cx})");
    // The point may sit on a link's outline; a link colour within a pixel of it.
    let bluish = (-1..=1)
        .flat_map(|dy| (-1..=1).map(move |dx| (dx, dy)))
        .map(|(dx, dy)| pixel(&image, hx + f64::from(dx), hy + f64::from(dy)))
        .any(|[r, _, b]| u16::from(b) > u16::from(r) + 30);
    assert!(bluish, "a link colour where the hand's nearest point projects ({hx:.0}, {hy:.0})");
    assert_eq!(pixel(&image, 1.0, 1.0), draw::BACKGROUND, "a corner is background");
}

#[test]
fn points_inside_the_object_are_counted_and_marked_red() {
    let hand = leap();
    let q = hand_at(&hand, DVec3::ZERO);
    let view = View { azimuth_deg: 30.0, elevation_deg: 25.0, label: String::new() };
    let framing = {
        let mut scene = Scene::new();
        let _ = scene.add_robot(&hand.model, &q).unwrap();
        scene.framing().unwrap()
    };
    // A 3 cm cube about the hand's point nearest this camera: the points around it are inside.
    let at = nearest_hand_point(&hand, &q, &view, &framing, 200);
    let cube = TriMesh::cuboid(Vec3::splat(0.03));
    let sdf = object_distance_grid(&cube, "cube").unwrap();
    let (scene, _, _, contacts) =
        hand_with_object(&hand.model, &q, &cube, &sdf, DAffine3::from_translation(at)).unwrap();
    assert!(contacts.inside > 3 && contacts.deepest > 0.003, "{contacts:?}");
    assert!(contacts.caption().contains("inside (deepest"), "{}", contacts.caption());
    let image = scene.render(&Backend::Cpu, &[view], &framing, 200).unwrap().remove(0);
    let red = image.data.chunks(3).filter(|p| *p == draw::INSIDE_COLOUR).count();
    assert!(red > 10, "inside points drawn in red: {red} pixels");
}

#[test]
fn sheets_and_views_check_their_input() {
    assert_eq!(View::around(4).unwrap().len(), 4);
    assert_eq!(View::around(4).unwrap().iter().filter(|v| v.elevation_deg > 45.0).count(), 1);
    assert!(View::around(0).is_err() && View::around(9).is_err());
    let tile = |w: u32| Image8 { width: w, height: 30, channels: 3, data: vec![0; (w * 30 * 3) as usize] };
    let sheet =
        contact_sheet(&[(tile(40), "a".into()), (tile(40), "b".into()), (tile(40), String::new())], 2, "t").unwrap();
    assert_eq!((sheet.width, sheet.height), (2 * 40 + 3 * 4, 26 + 2 * 30 + 3 * 4));
    assert!(contact_sheet(&[(tile(40), String::new()), (tile(41), String::new())], 2, "").is_err());
    assert!(contact_sheet(&[], 2, "").is_err());
    let empty = Scene::new();
    assert!(empty.framing().is_none());
    let framing = Framing { centre: DVec3::ZERO, radius: 1.0 };
    assert!(empty.render(&Backend::Cpu, &View::around(1).unwrap(), &framing, 64).is_err());
    let shrunk = shrink(&tile(40), 4);
    assert_eq!((shrunk.width, shrunk.height), (10, 7));
}
