//! Elastic recovery (`--max-restarts`): which ranks are back after a ring failed, and from
//! where the re-formed ring goes on.
//!
//! A rank whose ring fails reports where it stands (a survivor); a rank whose process died
//! or fell silent is lost, and a worker that registers takes its place (a replacement).
//! Once every rank is one or the other the ring is re-formed: the survivor that completed
//! the most steps donates its state (every replica's is the same after a step, its
//! BatchNorm statistics included, as they are averaged every step when restarts are
//! allowed), the others load it, and the run goes on after that step. The data order
//! depends on the step alone, so the run ends as one without the fault would.

use crate::mark::Point;

/// A re-formed ring: its generation, where it goes on, who donates and who loads.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Reformed {
    pub generation: u32,
    pub point: Point,
    pub donor: usize,
    /// Per rank: it does not hold the donor's state (a replacement, or a survivor behind).
    pub behind: Vec<bool>,
}

/// Each rank's part in a re-forming.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Member {
    /// Not heard from yet.
    Unaccounted,
    Survivor(Point),
    /// Its process is gone; a registering worker takes its place.
    Lost,
    Replaced,
}

#[derive(Debug)]
pub struct Recovery {
    max_restarts: u32,
    restarts: u32,
    /// The ring's generation: 0 as the run started, one more at each re-forming.
    generation: u32,
    /// The re-forming under way, each rank's part.
    reforming: Option<Vec<Member>>,
    /// The newest re-forming's outcome.
    reformed: Option<Reformed>,
}

/// Why a lost rank cannot be replaced.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum NoRestart {
    #[error("--max-restarts {0} used up")]
    UsedUp(u32),
    #[error("no --max-restarts")]
    NotAllowed,
    #[error("no rank is left to go on from")]
    NoSurvivor,
}

impl Recovery {
    pub fn new(max_restarts: u32) -> Self {
        Recovery {
            max_restarts,
            restarts: 0,
            generation: 0,
            reforming: None,
            reformed: None,
        }
    }

    pub fn generation(&self) -> u32 {
        self.generation
    }

    /// Restarts used so far.
    pub fn restarts(&self) -> u32 {
        self.restarts
    }

    /// Rank `rank` of `world` is lost: it counts as a restart, if one is left.
    pub fn lose(&mut self, rank: usize, world: usize) -> Result<(), NoRestart> {
        if self.max_restarts == 0 {
            return Err(NoRestart::NotAllowed);
        }
        if self.restarts == self.max_restarts {
            return Err(NoRestart::UsedUp(self.max_restarts));
        }
        let members = self.members(world);
        if members[rank] == Member::Lost || members[rank] == Member::Replaced {
            return Ok(());
        }
        let others_gone = members
            .iter()
            .enumerate()
            .all(|(r, m)| r == rank || matches!(m, Member::Lost | Member::Replaced));
        if others_gone {
            return Err(NoRestart::NoSurvivor);
        }
        members[rank] = Member::Lost;
        self.restarts += 1;
        Ok(())
    }

    /// Rank `rank` of `world` reports that the ring of `generation` failed, at `point`.
    /// A report about an older ring than the newest re-formed one is no news.
    pub fn survive(&mut self, rank: usize, world: usize, generation: u32, point: Point) {
        if generation < self.generation {
            return;
        }
        self.members(world)[rank] = Member::Survivor(point);
        self.complete();
    }

    /// The lost rank a registering worker takes, if there is one, and the generation of
    /// the ring it joins.
    pub fn replace(&mut self) -> Option<(usize, u32)> {
        let members = self.reforming.as_mut()?;
        let rank = members.iter().position(|m| *m == Member::Lost)?;
        members[rank] = Member::Replaced;
        let generation = self.generation + 1;
        self.complete();
        Some((rank, generation))
    }

    /// The re-forming of `generation`, once complete.
    pub fn reformed(&self, generation: u32) -> Option<&Reformed> {
        self.reformed
            .as_ref()
            .filter(|r| r.generation == generation)
    }

    /// The newest re-forming after `generation`, once complete.
    pub fn reformed_after(&self, generation: u32) -> Option<&Reformed> {
        self.reformed.as_ref().filter(|r| r.generation > generation)
    }

    fn members(&mut self, world: usize) -> &mut Vec<Member> {
        self.reforming
            .get_or_insert_with(|| vec![Member::Unaccounted; world])
    }

    /// Ends the re-forming once every rank is a survivor or a replacement, with at least one
    /// survivor to donate.
    fn complete(&mut self) {
        let Some(members) = &self.reforming else {
            return;
        };
        let back = |m: &Member| matches!(m, Member::Survivor(_) | Member::Replaced);
        if !members.iter().all(back) {
            return;
        }
        let survivors = members.iter().enumerate().filter_map(|(rank, m)| match m {
            Member::Survivor(point) => Some((rank, *point)),
            _ => None,
        });
        // The first of those that came furthest.
        let Some((donor, point)) = survivors.fold(
            None,
            |best: Option<(usize, Point)>, (rank, point)| match best {
                Some((_, b)) if b.global_step >= point.global_step => best,
                _ => Some((rank, point)),
            },
        ) else {
            return;
        };
        let behind = members
            .iter()
            .map(|m| !matches!(m, Member::Survivor(p) if p.global_step == point.global_step))
            .collect();
        self.generation += 1;
        self.reformed = Some(Reformed {
            generation: self.generation,
            point,
            donor,
            behind,
        });
        self.reforming = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(global_step: u64) -> Point {
        Point {
            epoch: 1,
            step: global_step - 4,
            global_step,
        }
    }

    #[test]
    fn a_lost_rank_is_replaced_and_the_survivor_furthest_on_donates() {
        let mut recovery = Recovery::new(1);
        recovery.survive(2, 3, 0, at(6));
        assert_eq!(recovery.replace(), None, "nobody lost yet");
        recovery.lose(1, 3).unwrap();
        recovery.survive(0, 3, 0, at(7));
        assert_eq!(recovery.reformed(1), None, "rank 1 is not back yet");
        assert_eq!(recovery.replace(), Some((1, 1)));
        let reformed = recovery.reformed(1).unwrap();
        assert_eq!(reformed.point, at(7));
        assert_eq!(reformed.donor, 0);
        assert_eq!(reformed.behind, [false, true, true]);
        assert_eq!((recovery.generation(), recovery.restarts()), (1, 1));
        // A second loss has no restart left.
        assert_eq!(recovery.lose(0, 3), Err(NoRestart::UsedUp(1)));
        assert_eq!(Recovery::new(0).lose(0, 2), Err(NoRestart::NotAllowed));
        assert_eq!(Recovery::new(3).lose(0, 1), Err(NoRestart::NoSurvivor));
    }

    #[test]
    fn a_ring_that_failed_with_nobody_lost_re_forms_with_its_ranks() {
        let mut recovery = Recovery::new(2);
        recovery.survive(0, 2, 0, at(5));
        recovery.survive(1, 2, 0, at(5));
        let reformed = recovery.reformed_after(0).unwrap();
        assert_eq!(
            (reformed.donor, &reformed.behind[..]),
            (0, &[false, false][..])
        );
        assert_eq!(recovery.restarts(), 0);
        // A late report about the old ring starts no re-forming.
        recovery.survive(1, 2, 0, at(5));
        recovery.survive(0, 2, 0, at(5));
        assert_eq!(recovery.generation(), 1);
    }
}
