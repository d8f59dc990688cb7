//! The recent views a causal depth stage compares the current one against: a bounded
//! history in arrival order, the oldest dropped first.

use std::collections::VecDeque;

/// At most `capacity` views, oldest first.
#[derive(Debug, Clone)]
pub struct RecentViews<T> {
    capacity: usize,
    views: VecDeque<T>,
}

impl<T> RecentViews<T> {
    /// An empty history holding at most `capacity` views (at least 1).
    pub fn new(capacity: usize) -> Self {
        RecentViews { capacity: capacity.max(1), views: VecDeque::new() }
    }

    /// The most views held.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Adds the newest view, dropping the oldest beyond the capacity.
    pub fn push(&mut self, view: T) {
        self.views.push_back(view);
        while self.views.len() > self.capacity {
            self.views.pop_front();
        }
    }

    /// Views held.
    pub fn len(&self) -> usize {
        self.views.len()
    }

    pub fn is_empty(&self) -> bool {
        self.views.is_empty()
    }

    /// Forgets every view (a new scene version with `--scene-update reset`).
    pub fn clear(&mut self) {
        self.views.clear();
    }

    /// The views, oldest first.
    pub fn iter(&self) -> impl Iterator<Item = &T> {
        self.views.iter()
    }

    /// The newest view.
    pub fn newest(&self) -> Option<&T> {
        self.views.back()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_oldest_view_goes_first() {
        let mut r = RecentViews::new(3);
        for i in 0..5 {
            r.push(i);
        }
        assert_eq!(r.iter().copied().collect::<Vec<_>>(), vec![2, 3, 4]);
        assert_eq!((r.len(), r.newest()), (3, Some(&4)));
        r.clear();
        assert!(r.is_empty());
        assert_eq!(RecentViews::<u8>::new(0).capacity(), 1);
    }
}
