; The kitchen task domain of the Fast Downward baseline (planner/baselines/fast_downward.py), STRIPS with typing.
;
; Every fact in it comes from a request's `constraints` lines (planner.task_language) and its goal sentence:
;   "X door is closed"  -> (container X) (door-closed X)      "X door is open" -> (container X) (accessible X)
;   "X is inside Y"     -> (movable X) (in X Y) (container Y)  "X is on Y"      -> (movable X) (on X Y) (surface Y)
;   "X is held"         -> (movable X) (holding hand_k X)
; plus: the goal's region and containers are containers; an object with no location fact and no door (the counter)
; is a surface; every object without a closed door is accessible, and every object not in a hand is standing.
; Geometry (space, collisions) is not modelled: that is what this baseline lacks, as in the seed.

(define (domain apivot-kitchen)
  (:requirements :strips :typing)
  (:types hand item)
  (:predicates
    (free ?h - hand)
    (holding ?h - hand ?o - item)
    (movable ?o - item)
    (container ?o - item)
    (surface ?o - item)
    (door-closed ?o - item)
    (accessible ?o - item)
    (standing ?o - item)
    (in ?o - item ?c - item)
    (on ?o - item ?s - item))

  ; open(obj): a free hand and a closed door.
  (:action open
    :parameters (?h - hand ?c - item)
    :precondition (and (free ?h) (door-closed ?c))
    :effect (and (not (door-closed ?c)) (accessible ?c)))

  ; pick(obj) out of a container, which must not be shut.
  (:action pick-from-inside
    :parameters (?h - hand ?o - item ?c - item)
    :precondition (and (free ?h) (movable ?o) (in ?o ?c) (accessible ?c))
    :effect (and (not (free ?h)) (holding ?h ?o) (not (in ?o ?c)) (not (standing ?o))))

  ; pick(obj) off a surface or another object.
  (:action pick-from-on
    :parameters (?h - hand ?o - item ?s - item)
    :precondition (and (free ?h) (movable ?o) (on ?o ?s))
    :effect (and (not (free ?h)) (holding ?h ?o) (not (on ?o ?s)) (not (standing ?o))))

  ; place(obj, target, u, v) into an open container that is not itself in a hand.
  (:action place-inside
    :parameters (?h - hand ?o - item ?c - item)
    :precondition (and (holding ?h ?o) (container ?c) (accessible ?c) (standing ?c))
    :effect (and (free ?h) (not (holding ?h ?o)) (in ?o ?c) (standing ?o)))

  ; place(obj, target, u, v) onto a surface.
  (:action place-on
    :parameters (?h - hand ?o - item ?s - item)
    :precondition (and (holding ?h ?o) (surface ?s) (standing ?s))
    :effect (and (free ?h) (not (holding ?h ?o)) (on ?o ?s) (standing ?o))))
